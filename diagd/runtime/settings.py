"""Calibration settings a tester may write over UDS (0x2E), applied to the running diagnoser.

Keys (as persisted in the DTC store's settings table, see docs/uds.md):
``detection.threshold_scale`` (factor on the model file's per-channel thresholds),
``detection.combined_threshold``, ``detection.filter_x`` (eq. 8 constant) and
``isolation.threshold``. Values always apply to the model file's own settings, so a scale
written twice does not compound. Unknown keys and out-of-range values are refused: keys and
ranges are ``diagd.diagnosis.calibration``'s, the same table the UDS DIDs are checked with.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from diagd.diagnosis.calibration import RANGES, SettingError, check
from diagd.diagnosis.detect import DetectorConfig


class SettingsApplier:
    """Applies settings to one diagnoser, always relative to the values it was loaded with."""

    def __init__(self, diagnoser: Any) -> None:
        self.current: dict[str, float] = {}
        self._bind(diagnoser)

    def _bind(self, diagnoser: Any) -> None:
        self.diagnoser = diagnoser
        self.base_detector: DetectorConfig = diagnoser.detector
        clf = getattr(diagnoser, "classifier", None)
        self.base_isolation = getattr(clf, "threshold", None)

    def rebind(self, diagnoser: Any, *layers: Mapping[str, Any]) -> list[str]:
        """Serve another diagnoser (a reloaded model): the settings start afresh from its own
        values, then each of ``layers`` is applied in order (later ones win, e.g. the config
        file's, then the ones written over UDS). Returns the problems, as `apply`."""
        self._bind(diagnoser)
        self.current = {}
        problems: list[str] = []
        for layer in layers:
            problems += self.apply(layer)
        if not layers:
            self._rebuild()
        return problems

    def apply(self, settings: Mapping[str, Any]) -> list[str]:
        """Apply every known key in ``settings``; returns problems (bad keys/values skipped)."""
        problems = []
        for key, value in settings.items():
            if key not in RANGES:
                continue  # other settings in the store are not ours
            try:
                self.current[key] = check(key, value)
            except SettingError as exc:
                problems.append(str(exc))
        self._rebuild()
        return problems

    def set(self, key: str, value: Any) -> None:
        self.current[key] = check(key, value)
        self._rebuild()

    def _rebuild(self) -> None:
        b = self.base_detector
        scale = self.current.get("detection.threshold_scale", 1.0)
        cfg = dataclasses.replace(
            b,
            hi=tuple(v * scale for v in b.hi),
            lo=tuple(v * scale for v in b.lo),
            combined=self.current.get("detection.combined_threshold", b.combined),
            filter_x=self.current.get("detection.filter_x", b.filter_x),
        )
        d = self.diagnoser
        d.set_detector(cfg)
        clf = getattr(d, "classifier", None)
        if clf is not None and self.base_isolation is not None:
            clf.threshold = self.current.get("isolation.threshold", self.base_isolation)
