"""The ``--trace`` CSV: one row per diagnosed sample, so anyone can score diagd against truth.

Columns (a contract): ``sample,time_s,res_speed,res_pressure,res_temperature,res_combined,
detected,fault,confidence``. ``sample`` counts samples from 0 in the replayed log(s), ``fault``
is ``none`` or the isolated kind, ``detected`` is 0/1.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import IO

from diagd.schema import TRACE_COLUMNS, Sample, Verdict


class TraceWriter:
    def __init__(self, path: str | Path) -> None:
        if str(path) == "-":
            self._fh: IO[str] = sys.stdout
            self._own = False
        else:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._fh = p.open("w", encoding="utf-8", newline="")
            self._own = True
        self._fh.write(",".join(TRACE_COLUMNS) + "\n")
        self.rows = 0

    def write(self, sample: Sample, v: Verdict) -> None:
        rs, rp, rt = v.residuals
        self._fh.write(
            f"{self.rows},{sample.time_s:.6f},{rs:.6g},{rp:.6g},{rt:.6g},{v.combined:.6g},"
            f"{int(v.detected)},{v.fault},{v.confidence:.4f}\n"
        )
        self.rows += 1

    def close(self) -> None:
        if self._own:
            self._fh.close()
        else:
            self._fh.flush()

    def write_arrays(self, time_s, verdicts) -> None:
        """Rows for a whole batch (``diagd.diagnosis.pipeline.VerdictArrays``), same text as ``write``."""
        r = verdicts.residuals.tolist()
        comb = verdicts.combined.tolist()
        det = verdicts.detected.tolist()
        fault = verdicts.fault.tolist()
        conf = verdicts.confidence.tolist()
        t = list(map(float, time_s))
        k0 = self.rows
        lines = [
            f"{k0 + k},{t[k]:.6f},{r[k][0]:.6g},{r[k][1]:.6g},{r[k][2]:.6g},{comb[k]:.6g},"
            f"{int(det[k])},{fault[k]},{conf[k]:.4f}\n"
            for k in range(len(t))
        ]
        self._fh.writelines(lines)
        self.rows += len(lines)
