"""ISO-TP (ISO 15765-2) for both ends of the diagnostic link: the parameters diagd uses and
`IdFilteredStack`, a notifier-based ISO-TP stack that only queues frames of its own receive ID
(so the daemon's sensor frames never reach the ISO-TP threads)."""

from __future__ import annotations

from typing import Any

import can
import isotp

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

    def _on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._rxid and not msg.is_extended_id:
            super()._on_message_received(msg)

    def wake_reader(self) -> None:
        """Return a blocked ``recv`` at once (with None), so stopping takes no IDLE_POLL_S."""
        self.rx_queue.put(None)

    def stop(self) -> None:
        # The relay thread blocks in BufferedReader.get_message(IDLE_POLL_S): hand it a frame
        # that is not ours so it sees the stop request now (ISO-TP discards the frame).
        self.events.stop_requested.set()
        reader = self.buffered_reader
        if reader is not None:
            reader.on_message_received(
                can.Message(arbitration_id=self._rxid ^ 1, data=b"", is_extended_id=False)
            )
        super().stop()
