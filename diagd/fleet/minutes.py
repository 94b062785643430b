"""Per-minute residual statistics of one log: what drifts toward a threshold before a DTC sets.

:class:`MinuteStats` is a sink with the :class:`diagd.runtime.trace.TraceWriter` methods the
replay calls (``set_origin``, ``write``, ``write_arrays``), so a replay fills it as it would a
trace, without the CSV. Minutes count from the log's first frame; each operation cycle (a
backward jump of the time stamps) starts its own rows. Per minute and residual channel
(CHANNELS): the mean of the filtered residual (scaled units), its 1st and 99th percentiles, and
the share of the threshold each side reaches: ``share_hi = max(p99, 0) / hi`` and
``share_lo = max(-p1, 0) / lo`` (1.0: at the threshold); the combined residual (eq. 9) likewise
against its own threshold. Samples still warming up (model restart) are counted but left out
of the statistics; ``detections`` counts detected samples. A model with thresholds per
operating cell (``diagd.diagnosis.envelope``) is measured against its nominal thresholds: the
shares stay comparable across minutes that drive other cells.

Memory: the samples of the minute being filled are kept until it closes (3000 at 50 Hz).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from diagd.schema import CHANNELS

MINUTE_S = 60.0
STAT_COLUMNS: tuple[str, ...] = (
    *(f"{c}_{s}" for c in CHANNELS for s in ("mean", "p1", "p99", "share_lo", "share_hi")),
    "combined_mean",
    "combined_p99",
    "combined_share",
    "max_share",
)
SHARE_COLUMNS: tuple[str, ...] = (
    *(f"{c}_share_{side}" for c in CHANNELS for side in ("lo", "hi")),
    "combined_share",
)


class MinuteStats:
    """Collects (time, filtered residuals, combined, detected, warming up) and closes minutes.

    ``hi``/``lo``: the detector's per-channel thresholds (positive magnitudes, scaled units),
    ``combined``: eq. 9's threshold. ``minutes`` holds one dict per closed minute."""

    def __init__(self, hi, lo, combined: float) -> None:
        self.hi = np.asarray(hi, dtype=float)
        self.lo = np.asarray(lo, dtype=float)
        self.combined = float(combined)
        self.log_t0: float | None = None
        self.cycle = 0
        self.rows = 0  # samples seen (TraceWriter's counter)
        self.minutes: list[dict[str, Any]] = []
        self._open: tuple[int, int] | None = None  # (cycle, minute) being filled
        self._parts: list[tuple[np.ndarray, ...]] = []
        self._one: list[tuple[float, float, float, float, float, bool, bool]] = []

    # -- the TraceWriter side ---------------------------------------------------------------
    def set_origin(self, t: float) -> None:
        """A new operation cycle starts at frame time ``t`` (the first one: the log's start)."""
        self._drain()
        self._close()
        if self.log_t0 is None:
            self.log_t0 = float(t)
        self.cycle += 1

    def write(self, sample: Any, v: Any) -> None:
        """One verdict (the frame-by-frame replay)."""
        r = v.residuals
        self._one.append(
            (sample.time_s, r[0], r[1], r[2], v.combined, bool(v.detected), bool(v.warming_up))
        )
        self.rows += 1
        if len(self._one) >= 4096:
            self._drain()

    def write_arrays(self, time_s: Any, verdicts: Any, stop: int | None = None) -> None:
        """A batch of verdicts (``diagd.diagnosis.pipeline.VerdictArrays``), the first ``stop``."""
        self._drain()
        n = len(time_s) if stop is None else int(stop)
        if n:
            self._add(
                np.asarray(time_s[:n], dtype=float),
                np.asarray(verdicts.residuals[:n], dtype=float),
                np.asarray(verdicts.combined[:n], dtype=float),
                np.asarray(verdicts.detected[:n], dtype=bool),
                np.asarray(verdicts.warming_up[:n], dtype=bool),
            )
            self.rows += n

    def close(self) -> list[dict[str, Any]]:
        """Close the last minute; returns ``minutes``."""
        self._drain()
        self._close()
        return self.minutes

    # -- minutes ----------------------------------------------------------------------------
    def _drain(self) -> None:
        if not self._one:
            return
        a = np.asarray([row[:5] for row in self._one], dtype=float)
        det = np.asarray([row[5] for row in self._one], dtype=bool)
        warm = np.asarray([row[6] for row in self._one], dtype=bool)
        self._one = []
        self._add(a[:, 0], a[:, 1:4], a[:, 4], det, warm)

    def _add(self, t, res, comb, det, warm) -> None:
        if self.log_t0 is None:
            self.set_origin(float(t[0]))
        minute = np.floor((t - self.log_t0) / MINUTE_S).astype(np.int64)
        # runs of equal minutes (time stamps within a cycle rarely go back, but may)
        cuts = np.flatnonzero(minute[1:] != minute[:-1]) + 1
        bounds = [0, *cuts.tolist(), len(t)]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            key = (self.cycle, int(minute[a]))
            if key != self._open:
                self._close()
                self._open = key
            self._parts.append((res[a:b], comb[a:b], det[a:b], warm[a:b]))

    def _close(self) -> None:
        if self._open is None:
            return
        cycle, minute = self._open
        res = np.concatenate([p[0] for p in self._parts])
        comb = np.concatenate([p[1] for p in self._parts])
        det = np.concatenate([p[2] for p in self._parts])
        warm = np.concatenate([p[3] for p in self._parts])
        self._open, self._parts = None, []
        row: dict[str, Any] = {
            "cycle": cycle,
            "minute": minute,
            "elapsed_s": minute * MINUTE_S,
            "samples": len(res),
            "trusted": int((~warm).sum()),
            "detections": int(det.sum()),
        }
        row.update(self.stats(res[~warm], comb[~warm]))
        self.minutes.append(row)

    def stats(self, res: np.ndarray, comb: np.ndarray) -> dict[str, float | None]:
        """The STAT_COLUMNS of filtered residuals ``res`` (N, 3) and combined ``comb`` (N,);
        all None for N = 0."""
        if len(res) == 0:
            return dict.fromkeys(STAT_COLUMNS)
        out: dict[str, float | None] = {}
        mean = res.mean(axis=0)
        p1, p99 = np.quantile(res, [0.01, 0.99], axis=0)
        share_hi = np.maximum(p99, 0.0) / self.hi
        share_lo = np.maximum(-p1, 0.0) / self.lo
        for k, c in enumerate(CHANNELS):
            out[f"{c}_mean"] = float(mean[k])
            out[f"{c}_p1"] = float(p1[k])
            out[f"{c}_p99"] = float(p99[k])
            out[f"{c}_share_lo"] = float(share_lo[k])
            out[f"{c}_share_hi"] = float(share_hi[k])
        cp99 = float(np.quantile(comb, 0.99))
        combined_share = cp99 / self.combined
        out["combined_mean"] = float(comb.mean())
        out["combined_p99"] = cp99
        out["combined_share"] = combined_share
        out["max_share"] = float(max(share_hi.max(), share_lo.max(), combined_share))
        return out
