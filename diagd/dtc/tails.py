"""A fault's tail: which fault's DTC a detection isolated as another fault counts for.

After a fault goes away the engine takes seconds to settle (speed recovers through its inertia):
a speed-only residual then looks like the injector fault's. Detections isolated as fault B
within `TAIL_S` of the last detection isolated as fault A != B, once A has been isolated for
`ESTABLISHED_S`, count for A, while no `QUIET_S` without an isolated detection came between. Measured with
the shipped model (bench/single_faults.py, 50 runs): without it every air-leak run also confirmed
P026C; the tails last up to 3.7 s (evaluate's settling is 3 s). Times are engine time, s.
"""

from __future__ import annotations

import math

from diagd.schema import NO_FAULT

TAIL_S = 4.0
# ... once that fault has been isolated for this long (a fault isolated for a moment at another's
# onset takes nothing over)
ESTABLISHED_S = 1.0
# ... and while the detections go on: after this long without one the engine has settled and
# the next detection is a fault of its own
QUIET_S = 1.0


class FaultTails:
    """The tail rule over one stream of verdicts (module docstring); ``tail_s`` 0: off.
    ``results``: detections counted for another fault than the one they were isolated as."""

    def __init__(self, tail_s: float = TAIL_S) -> None:
        if not (isinstance(tail_s, int | float) and math.isfinite(tail_s) and tail_s >= 0):
            raise ValueError(f"tail_s must be a number >= 0 (seconds), got {tail_s!r}")
        self.tail_s = float(tail_s)
        # (fault, first, last verdict time) of the fault isolated last, while it goes on
        self.own: tuple[str, float, float] | None = None
        # verdict time of the last isolated detection (an unisolated one changes nothing: a
        # DTC memory with nothing to do skips it, diagd.dtc.manager's quiet path)
        self.last_detected: float | None = None
        self.results = 0

    def restart(self) -> None:
        """A new operation cycle: no tail carries over."""
        self.own = None
        self.last_detected = None

    def forget(self, faults: set[str]) -> None:
        """The DTCs of ``faults`` were cleared: a tail of one of them takes nothing over."""
        if self.own is not None and self.own[0] in faults:
            self.own = None

    def counts_for(self, fault: str, t: float, detected: bool) -> str:
        """The fault whose DTC a verdict isolated as ``fault`` at time ``t`` (s) counts for."""
        if not detected or fault == NO_FAULT:
            return fault
        going_on = self.last_detected is not None and 0.0 <= t - self.last_detected <= QUIET_S
        self.last_detected = t
        own = self.own
        if own is not None and 0.0 <= t - own[2] <= self.tail_s:
            if fault == own[0]:
                self.own = (fault, own[1], t)
                return fault
            if going_on and own[2] - own[1] >= ESTABLISHED_S:
                self.results += 1
                return own[0]
        self.own = (fault, t, t)
        return fault
