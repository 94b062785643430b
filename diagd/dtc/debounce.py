"""AUTOSAR DEM counter-based debouncing: test results and the sint8 fault detection counter.

A monitor reports one test result per check (AUTOSAR ``Dem_EventStatusType`` names):
PREFAILED/PREPASSED move the fault detection counter (FDC) by a step, FAILED/PASSED set it to
the threshold directly. `Debounce` is the per-DTC configuration; `DIRECT` is the one for
monitors that qualify their results themselves (U0100, U0401).
"""

from __future__ import annotations

from dataclasses import dataclass

# Test results (AUTOSAR Dem_EventStatusType names).
PREPASSED = "PREPASSED"
PREFAILED = "PREFAILED"
PASSED = "PASSED"
FAILED = "FAILED"

FDC_MIN = -128
FDC_MAX = 127


@dataclass(frozen=True, slots=True)
class Debounce:
    """AUTOSAR DEM counter-based debounce on the sint8 fault detection counter."""

    inc_step: int = 7  # added per PREFAILED sample: 19 samples (0.38 s at 20 ms) from 0 to +127
    dec_step: int = 7  # subtracted per PREPASSED sample: isolated glitches cancel out
    failed_threshold: int = FDC_MAX
    passed_threshold: int = FDC_MIN
    jump_up: bool = True  # a PREFAILED below jump_up_value starts from it (quick re-detection)
    jump_up_value: int = 0
    jump_down: bool = False  # no jump-down: a flickering verdict can still confirm
    jump_down_value: int = 0

    def __post_init__(self) -> None:
        if not (FDC_MIN <= self.passed_threshold < 0 < self.failed_threshold <= FDC_MAX):
            raise ValueError("thresholds must satisfy -128 <= passed < 0 < failed <= 127")
        if self.inc_step < 1 or self.dec_step < 1:
            raise ValueError("debounce steps must be >= 1")

    def prefailed(self, fdc: int) -> int:
        if self.jump_up and fdc < self.jump_up_value:
            fdc = self.jump_up_value
        return min(fdc + self.inc_step, self.failed_threshold)

    def prepassed(self, fdc: int) -> int:
        if self.jump_down and fdc > self.jump_down_value:
            fdc = self.jump_down_value
        return max(fdc - self.dec_step, self.passed_threshold)

    def samples_to_fail(self, fdc: int = 0) -> int:
        """Consecutive PREFAILED samples from ``fdc`` until FAILED."""
        n = 0
        while fdc < self.failed_threshold:
            fdc, n = self.prefailed(fdc), n + 1
        return n

    def samples_to_pass(self, fdc: int = FDC_MAX) -> int:
        """Consecutive PREPASSED samples from ``fdc`` until PASSED."""
        n = 0
        while fdc > self.passed_threshold:
            fdc, n = self.prepassed(fdc), n + 1
        return n


DIRECT = Debounce(inc_step=255, dec_step=255, jump_up=False)  # monitors that qualify themselves
