"""The diagnostic server's ECU-level services: ECUReset (0x11), CommunicationControl (0x28) and
ControlDTCSetting (0x85), and the state they switch.

`EcuServices` is a part of `diagd.uds.handler.UdsHandler` (a base class): each method takes the
request payload and returns the positive response or raises `Nrc`. Effects outside the handler
go through its `diagd.uds.ports.EcuControl` (``self.control``, the daemon) and the DTC memory's
``set_status_updates``; the reset itself runs after the positive response has been sent
(``self._after``, see `UdsHandler.process`). Without a ``control`` (a server not joined to a
daemon) a reset resets the server's own state and 0x28 has no DIAG frames to switch.
"""

from __future__ import annotations

from collections.abc import Callable

from diagd.uds.config import HandlerStats
from diagd.uds.constants import (
    NRC_INCORRECT_MESSAGE_LENGTH,
    NRC_REQUEST_OUT_OF_RANGE,
    NRC_SUBFUNCTION_NOT_SUPPORTED,
    Nrc,
)
from diagd.uds.ports import DtcMemory, EcuControl

RESET_KINDS = {0x01: "hard", 0x03: "soft"}  # ECUReset sub-functions offered
COMM_ENABLE_RX_AND_TX = 0x00
COMM_ENABLE_RX_DISABLE_TX = 0x01
COMM_NORMAL_MESSAGES = 0x01  # communicationType bit 0; bit 1 = network management
DTC_SETTING_ON = 0x01
DTC_SETTING_OFF = 0x02
ALL_DTC_GROUP = b"\xff\xff\xff"


class EcuServices:
    """0x11, 0x28 and 0x85 over ``self.control`` and ``self.dtc``."""

    dtc: DtcMemory
    control: EcuControl | None
    stats: HandlerStats
    _after: Callable[[], None] | None
    diag_tx_on: bool
    dtc_setting_on: bool

    def _reset_state(self) -> None:  # UdsHandler: session, security, routines back to boot
        raise NotImplementedError

    # -- ECUReset ------------------------------------------------------------------------------
    def _ecu_reset(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        kind = RESET_KINDS.get(sub)
        if kind is None:
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if len(p) != 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        self._after = lambda: self._do_reset(kind)  # once the positive response is out
        return bytes([0x51, sub])

    def _do_reset(self, kind: str) -> None:
        """The reset: the server's state as after a start, then the daemon's part. DTC memory
        and the SecurityAccess counter and delay timer are kept."""
        self.stats.resets += 1
        self._reset_state()
        self._restore_controls()
        if self.control is not None:
            try:
                self.control.ecu_reset(kind)
            except Exception as exc:  # already answered positively: counted and noted
                self.stats.hook_errors += 1
                self.stats.last_error = f"ecu_reset {kind}: {type(exc).__name__}: {exc}"

    # -- CommunicationControl ------------------------------------------------------------------
    def _communication_control(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        if sub not in (COMM_ENABLE_RX_AND_TX, COMM_ENABLE_RX_DISABLE_TX):
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)  # reception is never switched off
        if len(p) != 3:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        ctype = p[2]
        messages, subnet = ctype & 0x03, ctype >> 4
        if messages == 0 or ctype & 0x0C or subnet not in (0x0, 0xF):
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)  # no message type, reserved bits, a subnet
        if messages & COMM_NORMAL_MESSAGES:  # diagd sends no network management messages
            self._set_diag_tx(sub == COMM_ENABLE_RX_AND_TX)
        return bytes([0x68, sub])

    def _set_diag_tx(self, on: bool) -> None:
        if self.control is not None:
            self.control.set_diag_transmission(on)
        self.diag_tx_on = on

    # -- ControlDTCSetting ---------------------------------------------------------------------
    def _control_dtc_setting(self, p: bytes) -> bytes:
        if len(p) < 2:
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        sub = p[1] & 0x7F
        if sub not in (DTC_SETTING_ON, DTC_SETTING_OFF):
            raise Nrc(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if len(p) not in (2, 5):  # optional DTCSettingControlOptionRecord: a DTC group
            raise Nrc(NRC_INCORRECT_MESSAGE_LENGTH)
        if len(p) == 5 and p[2:5] != ALL_DTC_GROUP:
            raise Nrc(NRC_REQUEST_OUT_OF_RANGE)  # only all DTCs together
        self._set_dtc_setting(sub == DTC_SETTING_ON)
        return bytes([0xC5, sub])

    def _set_dtc_setting(self, on: bool) -> None:
        self.dtc.set_status_updates(on)
        self.dtc_setting_on = on

    def _restore_controls(self) -> None:
        """Back to normal (leaving to the default session, S3 timeout, reset): DTC status
        updates and diagd's DIAG frames on."""
        if not self.dtc_setting_on:
            self._set_dtc_setting(True)
        if not self.diag_tx_on:
            self._set_diag_tx(True)
