"""The tester side of the diagnostic link, with udsoncan, for the tests, the bench and scripts:
`client_config` (every diagd DID codec, snapshot and extended-data sizes, SecurityAccess),
`FunctionalConnection` (functional requests the way a scan tool sends them) and `UdsTester`."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import can
import isotp
import udsoncan
import udsoncan.client
import udsoncan.configs
import udsoncan.exceptions
from udsoncan.connections import BaseConnection, PythonIsoTpConnection

from diagd.uds.codecs import DIDS, EXTENDED_DATA_SIZE
from diagd.uds.config import UdsConfig
from diagd.uds.constants import NEGATIVE_RESPONSE, NRC_RESPONSE_PENDING
from diagd.uds.security import SecurityConfig, udsoncan_security_algo
from diagd.uds.transport import IdFilteredStack, isotp_params

if TYPE_CHECKING:
    from udsoncan.typing import ClientConfig


def client_config(
    secret: bytes | None = None, *, key_len: int = SecurityConfig().key_len, **overrides: Any
) -> ClientConfig:
    """A udsoncan client configuration that decodes every diagd DID, the snapshot and the
    extended data, and unlocks SecurityAccess with ``secret`` (keys of ``key_len`` bytes)."""
    cfg: dict[str, Any] = dict(udsoncan.configs.default_client_config)
    cfg["data_identifiers"] = {d.did: d.codec for d in DIDS}
    cfg["extended_data_size"] = EXTENDED_DATA_SIZE
    cfg["security_algo"] = udsoncan_security_algo
    cfg["security_algo_params"] = {"secret": secret or b"", "key_len": key_len}
    cfg.update(overrides)
    return cast("ClientConfig", cfg)  # udsoncan's defaults with its own keys set


class FunctionalConnection(BaseConnection):
    """udsoncan connection for functional requests the way a scan tool sends them.

    The request goes out as one ISO-TP single frame on the functional ID (0x7DF); the answer
    comes from the ECU's physical response ID through ``physical_stack``, whose flow control
    frames go to the ECU's physical request ID, as ISO 15765-4 requires.
    """

    def __init__(
        self,
        bus: can.BusABC,
        physical_stack: isotp.TransportLayer,
        *,
        functional_id: int = 0x7DF,
        padding: int | None = 0xAA,
        name: str | None = None,
    ) -> None:
        super().__init__(name)
        self.bus = bus
        self.stack = physical_stack
        self.functional_id = functional_id
        self.padding = padding
        self.opened = False

    def open(self) -> FunctionalConnection:
        if not self.stack.started:
            self.stack.start()
        self.opened = True
        return self

    def close(self) -> None:
        self.opened = False

    def is_open(self) -> bool:
        return self.opened

    def __exit__(self, *exc: object) -> None:
        self.close()

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        if not 1 <= len(payload) <= 7:
            raise ValueError("functional requests are ISO-TP single frames: 1..7 bytes")
        data = bytes([len(payload)]) + bytes(payload)
        if self.padding is not None:
            data = data.ljust(8, bytes([self.padding]))
        self.bus.send(
            can.Message(arbitration_id=self.functional_id, data=data, is_extended_id=False)
        )

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        frame = self.stack.recv(block=True, timeout=timeout)
        if frame is None:
            raise udsoncan.exceptions.TimeoutException(
                f"no response on the physical response ID within {timeout} s"
            )
        return bytes(frame)

    def empty_rxqueue(self) -> None:
        self.stack.clear_rx_queue()

    def empty_txqueue(self) -> None:
        pass


class UdsTester:
    """A udsoncan tester on a bus and notifier: ``.client`` (physical) and ``.functional``
    (functional requests, answers on the physical response ID). Context manager."""

    def __init__(
        self,
        bus: can.BusABC,
        notifier: can.Notifier,
        *,
        config: UdsConfig | None = None,
        secret: bytes | None = None,
        request_timeout: float = 2.0,
        **client_overrides: Any,
    ) -> None:
        cfg = config or UdsConfig()
        self.stack = IdFilteredStack(
            bus,
            notifier,
            cfg.physical_txid,
            address=isotp.Address(
                isotp.AddressingMode.Normal_11bits, txid=cfg.physical_rxid, rxid=cfg.physical_txid
            ),
            params=isotp_params(cfg),
        )
        ccfg = client_config(
            secret,
            key_len=cfg.security.key_len,
            request_timeout=request_timeout,
            **client_overrides,
        )
        self.connection = PythonIsoTpConnection(self.stack)
        self.client = udsoncan.client.Client(self.connection, config=ccfg)
        self.functional_connection = FunctionalConnection(
            bus, self.stack, functional_id=cfg.functional_rxid, padding=cfg.tx_padding
        )
        self.functional = udsoncan.client.Client(self.functional_connection, config=ccfg.copy())

    def open(self) -> UdsTester:
        self.client.open()  # starts the shared ISO-TP stack
        self.functional_connection.opened = True
        return self

    def close(self) -> None:
        self.functional_connection.close()
        self.client.close()

    def __enter__(self) -> UdsTester:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def obd(self, payload: bytes, *, timeout: float = 1.0) -> bytes | None:
        """Send one OBD-II request functionally (udsoncan has no OBD services); the answer or
        None if no ECU answered within ``timeout``."""
        conn = self.functional_connection
        conn.empty_rxqueue()
        conn.send(payload)
        while True:
            frame = conn.wait_frame(timeout=timeout)
            if frame is None or not (
                len(frame) == 3
                and frame[0] == NEGATIVE_RESPONSE
                and frame[2] == NRC_RESPONSE_PENDING
            ):
                return frame
