"""ISO-TP (ISO 15765-2) for both ends of the diagnostic link: the parameters diagd uses,
`IdFilteredStack`, a notifier-based ISO-TP stack that only queues frames of its own receive ID
(so the daemon's sensor frames never reach the ISO-TP threads), and `ServerStack`, the server's
one receive path for physical and functional requests.

`ServerStack` queues the frames of both request IDs in the order the notifier delivers them
(bus order) to one ISO-TP relay and one processing thread: physical frames go through ISO-TP
(multi-frame requests, flow control, multi-frame answers), functional ones are single frames
(ISO 15765-4) unpacked on the same thread. So the requests come out of `recv` in the order
they were completed on the bus, whatever their addressing; a functional one is a
`FunctionalRequest`.
"""

from __future__ import annotations

from typing import Any

import can
import isotp
from isotp.can_message import CanMessage

from diagd.uds.config import UdsConfig
from diagd.uds.constants import ISOTP_MAX_PAYLOAD

# ISO-TP threads block on their queues and wake at once for a frame; this only sets how often
# an idle server wakes up (and how long stop() can take).
IDLE_POLL_S = 0.2


def isotp_params(config: UdsConfig) -> dict[str, Any]:
    """ISO-TP parameters for either side: 8-byte classic frames, STmin 0, no block size."""
    params: dict[str, Any] = {
        "stmin": 0,
        "blocksize": 0,
        "tx_data_length": 8,
        "tx_data_min_length": 8 if config.tx_padding is not None else None,
        "can_fd": False,
        "max_frame_size": ISOTP_MAX_PAYLOAD,
    }
    if config.tx_padding is not None:
        params["tx_padding"] = config.tx_padding
    else:
        params.pop("tx_data_min_length")
    return params


class IdFilteredStack(isotp.NotifierBasedCanStack):
    """NotifierBasedCanStack that queues only the frames of its own receive ID.

    The stock listener queues every frame on the bus for its relay thread, which the ISO-TP
    layer then discards; on the daemon's bus that is 100 sensor frames a second per stack.
    """

    def __init__(self, bus: can.BusABC, notifier: can.Notifier, rxid: int, **kwargs: Any):
        super().__init__(bus, notifier, **kwargs)
        self._rxid = rxid
        self._wake_id = rxid ^ 1  # a frame `stop` hands the relay thread (not ours: discarded)

    def _on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._rxid and not msg.is_extended_id:
            super()._on_message_received(msg)

    def wake_reader(self) -> None:
        """Return a blocked ``recv`` at once (with None), so stopping takes no IDLE_POLL_S."""
        self.rx_queue.put(None)  # type: ignore[arg-type]  # recv's "nothing" for the reader

    def stop(self) -> None:
        # The relay thread blocks in BufferedReader.get_message(IDLE_POLL_S): hand it a frame
        # that is not ours so it sees the stop request now (ISO-TP discards the frame).
        self.events.stop_requested.set()
        reader = self.buffered_reader
        if reader is not None:
            reader.on_message_received(
                can.Message(arbitration_id=self._wake_id, data=b"", is_extended_id=False)
            )
        super().stop()


def _short_first_frame(data) -> bool:
    """A first frame (PCI 1) whose length (FF_DL 1..7) would fit a single frame: ISO 15765-2
    has the receiver ignore it (on classic CAN FF_DL is at least 8; 0 escapes to 32 bits)."""
    if len(data) < 2 or data[0] >> 4 != 1:
        return False
    return 1 <= ((data[0] & 0x0F) << 8 | data[1]) <= 7


class FunctionalRequest(bytearray):
    """A request payload that arrived on the functional request ID."""


class ServerStack(IdFilteredStack):
    """The server's ISO-TP stack: physical requests on ``rxid`` (ISO-TP as usual), functional
    single frames on ``functional_rxid``, both through the one relay and processing thread, in
    bus order. ``recv`` returns a `FunctionalRequest` for a functional request; every answer
    leaves from the address's txid. A functional frame that is not a valid classic single frame
    goes to the error handler (ISO 15765-4 allows single frames only)."""

    def __init__(
        self, bus: can.BusABC, notifier: can.Notifier, rxid: int, functional_rxid: int, **kw: Any
    ):
        super().__init__(bus, notifier, rxid, **kw)
        self._functional_rxid = functional_rxid
        self._on_error = kw.get("error_handler")
        self._wake_id = next(i for i in (rxid ^ 1, rxid ^ 2, rxid ^ 3) if i != functional_rxid)

    def _on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._functional_rxid and not msg.is_extended_id:
            isotp.NotifierBasedCanStack._on_message_received(self, msg)
        else:
            super()._on_message_received(msg)

    def _read_relay_queue(self, timeout: float | None) -> CanMessage | None:
        # The processing thread's reader: functional frames are unpacked here, in order with
        # the physical ones around them, and never reach the physical reassembly.
        msg = super()._read_relay_queue(timeout)
        while msg is not None and (
            msg.arbitration_id == self._functional_rxid or _short_first_frame(msg.data)
        ):
            if msg.arbitration_id == self._functional_rxid:
                self._functional_frame(bytes(msg.data))
            elif self._on_error is not None:
                self._on_error(
                    isotp.errors.InvalidCanDataError(
                        "first frame announces fewer than 8 bytes (a single frame's length; "
                        f"ISO 15765-2: ignored): {bytes(msg.data).hex(' ')}"
                    )
                )
            msg = super()._read_relay_queue(0)
        return msg

    def _functional_frame(self, data: bytes) -> None:
        n = data[0] & 0x0F if data else 0
        if not data or data[0] >> 4 != 0 or not 1 <= n <= 7 or len(data) < 1 + n:
            if self._on_error is not None:
                self._on_error(
                    isotp.errors.InvalidCanDataError(
                        f"functional request is not a single frame: {data.hex(' ')}"
                    )
                )
            return
        self.rx_queue.put(FunctionalRequest(data[1 : 1 + n]))
