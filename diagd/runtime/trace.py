"""The ``--trace`` CSV: one row per diagnosed sample, so anyone can score diagd against truth.

Columns (a contract, in this order): ``sample,time_s,res_speed,res_pressure,res_temperature,
res_combined,detected,fault,confidence``, then ``elapsed_s,res_speed_rpm,res_map_kpa,res_mat_k``.
``sample`` counts samples from 0 over the replayed log(s); ``time_s`` is the log's own time
stamp, s; ``elapsed_s`` the seconds since the first frame of the current operation cycle (the
log file's first frame: the truth CSV's base); ``res_*`` are the filtered residuals, scaled
(dimensionless, what the thresholds are set in), and ``res_*_rpm/kpa/k`` the same in physical
units; ``fault`` is ``none`` or the isolated kind, ``detected`` is 0/1.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from diagd.errors import DiagdError
from diagd.schema import TRACE_HEADER, Sample, Verdict


class TraceError(DiagdError):
    """The trace file cannot be created."""


class TraceWriter:
    """Writes trace rows. ``spans``: the model's output spans (rpm, kPa, K per scaled unit),
    for the physical residual columns (NaN without them)."""

    def __init__(self, path: str | Path, spans: Sequence[float] | None = None) -> None:
        if str(path) == "-":
            self._fh: IO[str] | None = sys.stdout
            self._own = False
        else:
            p = Path(path)
            if not p.parent.is_dir():
                raise TraceError(f"--trace {p}: folder {p.parent} does not exist")
            try:
                self._fh = p.open("w", encoding="utf-8", newline="")
            except OSError as exc:
                raise TraceError(f"--trace {p}: cannot write ({exc.strerror or exc})") from None
            self._own = True
        self.path = str(path)
        self._spans = tuple(float(v) for v in spans) if spans is not None else (np.nan,) * 3
        self.origin_s: float | None = None
        self.rows = 0
        self.broken = False
        self._put(",".join(TRACE_HEADER) + "\n")

    def set_origin(self, t: float) -> None:
        """Frame time (s) ``elapsed_s`` counts from: the first frame of the cycle."""
        self.origin_s = float(t)

    def _put(self, text: str) -> None:
        if self._fh is None:
            return
        try:
            self._fh.write(text)
        except BrokenPipeError:  # `--trace - | head`: the reader left; diagnosis goes on
            self.broken = True
            self._fh = None

    def write(self, sample: Sample, v: Verdict) -> None:
        rs, rp, rt = v.residuals
        ks, kp, kt = self._spans
        t = sample.time_s
        if self.origin_s is None:
            self.origin_s = t
        self._put(
            f"{self.rows},{t:.6f},{rs:.6g},{rp:.6g},{rt:.6g},{v.combined:.6g},"
            f"{int(v.detected)},{v.fault},{v.confidence:.4f},"
            f"{t - self.origin_s:.6f},{rs * ks:.6g},{rp * kp:.6g},{rt * kt:.6g}\n"
        )
        self.rows += 1

    def write_arrays(self, time_s: Any, verdicts: Any, stop: int | None = None) -> None:
        """Rows for a batch (``diagd.diagnosis.pipeline.VerdictArrays``), the first ``stop``
        of them (default all), same text as ``write``."""
        n = len(time_s) if stop is None else int(stop)
        if n == 0:
            return
        t = np.asarray(time_s[:n], dtype=float)
        if self.origin_s is None:
            self.origin_s = float(t[0])
        res = np.asarray(verdicts.residuals[:n], dtype=float)
        phys = (res * np.asarray(self._spans)).tolist()
        r = res.tolist()
        comb = verdicts.combined[:n].tolist()
        det = verdicts.detected[:n].tolist()
        fault = verdicts.fault[:n].tolist()
        conf = verdicts.confidence[:n].tolist()
        el = (t - self.origin_s).tolist()
        tl = t.tolist()
        k0 = self.rows
        self._put(
            "".join(
                f"{k0 + k},{tl[k]:.6f},{r[k][0]:.6g},{r[k][1]:.6g},{r[k][2]:.6g},{comb[k]:.6g},"
                f"{int(det[k])},{fault[k]},{conf[k]:.4f},"
                f"{el[k]:.6f},{phys[k][0]:.6g},{phys[k][1]:.6g},{phys[k][2]:.6g}\n"
                for k in range(n)
            )
        )
        self.rows += n

    def close(self) -> None:
        if self._fh is None:
            return
        try:
            if self._own:
                self._fh.close()
            else:
                self._fh.flush()
        except BrokenPipeError:
            self.broken = True
