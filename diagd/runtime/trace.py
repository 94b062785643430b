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

from diagd.diagnosis import kernels
from diagd.errors import DiagdError
from diagd.schema import TRACE_HEADER, Sample, Verdict

TEXT_BLOCK = 16384  # rows formatted at a time by write_arrays


class TraceError(DiagdError):
    """The trace file cannot be created."""


class TraceWriter:
    """Writes trace rows. ``spans``: the model's output spans (rpm, kPa, K per scaled unit),
    for the physical residual columns (NaN without them). ``grid_s``: the sampling grid of a
    vehicle's signal map (s); ``sample`` then counts grid steps from each cycle's first sample,
    missing steps included, so it lines up with a truth CSV in the same period."""

    def __init__(
        self, path: str | Path, spans: Sequence[float] | None = None, grid_s: float | None = None
    ) -> None:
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
        self._grid_s = grid_s
        self._grid: tuple[int, float] | None = None  # (sample number, time) of the cycle start
        self._last_sample = -1
        self.broken = False
        self._put(",".join(TRACE_HEADER) + "\n")

    def set_origin(self, t: float) -> None:
        """Frame time (s) ``elapsed_s`` counts from: the first frame of the cycle."""
        self.origin_s = float(t)
        self._grid = None  # a new cycle: the grid starts afresh at its first sample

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
        k = self.rows
        if self._grid_s is not None:
            if self._grid is None:
                self._grid = (self._last_sample + 1, t)
            k = self._grid[0] + round((t - self._grid[1]) / self._grid_s)
            self._last_sample = k
        self._put(
            f"{k},{t:.6f},{rs:.6g},{rp:.6g},{rt:.6g},{v.combined:.6g},"
            f"{int(v.detected)},{v.fault},{v.confidence:.4f},"
            f"{t - self.origin_s:.6f},{rs * ks:.6g},{rp * kp:.6g},{rt * kt:.6g}\n"
        )
        self.rows += 1

    def write_arrays(self, time_s: Any, verdicts: Any, stop: int | None = None) -> None:
        """Rows for a batch (``diagd.diagnosis.pipeline.VerdictArrays``), the first ``stop``
        of them (default all), same text as ``write``, formatted with numpy (``table_text``)
        or by the compiled kernel when it is loaded."""
        n = len(time_s) if stop is None else int(stop)
        if n == 0:
            return
        for k in range(0, n, TEXT_BLOCK):  # the text's byte matrix: about 200 B a row
            self._write_block(time_s, verdicts, k, min(k + TEXT_BLOCK, n))

    def _write_block(self, time_s: Any, verdicts: Any, a: int, b: int) -> None:
        n = b - a
        t = np.asarray(time_s[a:b], dtype=float)
        if self.origin_s is None:
            self.origin_s = float(t[0])
        res = np.asarray(verdicts.residuals[a:b], dtype=float)
        phys = res * np.asarray(self._spans)
        self._put(
            _text(
                [
                    (np.arange(self.rows, self.rows + n), "d"),
                    (t, ".6f"),
                    (res[:, 0], ".6g"),
                    (res[:, 1], ".6g"),
                    (res[:, 2], ".6g"),
                    (np.asarray(verdicts.combined[a:b], dtype=float), ".6g"),
                    (np.asarray(verdicts.detected[a:b], dtype=bool).astype(np.int64), "d"),
                    (verdicts.fault[a:b], "s"),
                    (np.asarray(verdicts.confidence[a:b], dtype=float), ".4f"),
                    (t - self.origin_s, ".6f"),
                    (phys[:, 0], ".6g"),
                    (phys[:, 1], ".6g"),
                    (phys[:, 2], ".6g"),
                ]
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


# -- CSV text without a Python format call per value --------------------------------------------
# Each column becomes a byte matrix (one row per value, NUL-padded); the rows are joined by
# commas and the NULs dropped. Floats are rounded exactly as Python's format() rounds them
# (correctly, half to even, on the exact binary value): the scaling by a power of ten is one
# correctly rounded operation, and a value whose scaled fraction lies too near one half to be
# sure, or outside the exact range, is formatted by Python instead.
_NUL = 0
_TIE_MARGIN = 2.0**-26  # well above the scaling's round-off (at most 2**-33 here)
_POW10 = np.array([10.0**k for k in range(23)])  # exact doubles


def _text(columns: list[tuple[Any, str]]) -> str:
    """:func:`table_text`, by the compiled kernel (``diagd.diagnosis.llvmtext``) when the batch
    kernels are loaded (a replay long enough to run the model on them), else by numpy."""
    kern = kernels.loaded()
    if kern is None:
        return table_text(columns)
    return kern.table_bytes(columns).decode("ascii")


def table_text(columns: list[tuple[Any, str]]) -> str:
    """CSV lines, one per row: ``",".join(format(v, spec) for v, spec in row)``, from columns
    of equal length; specs ``d`` (integers), ``.Nf``, ``.6g``, ``s`` (strings)."""
    parts = []
    for k, (values, spec) in enumerate(columns):
        if k:
            parts.append(np.full((len(values), 1), ord(","), dtype=np.uint8))
        parts.append(_column(values, spec))
    n = len(columns[0][0])
    parts.append(np.full((n, 1), ord("\n"), dtype=np.uint8))
    m = np.hstack(parts)
    return m[m != _NUL].tobytes().decode("ascii")


def _column(values: Any, spec: str) -> np.ndarray:
    if spec == "s":
        return _strings(values)
    if spec == "d":
        v = np.asarray(values, dtype=np.int64)
        return _fixed_digits(np.abs(v), v < 0, np.zeros(len(v), dtype=np.int64), 0)
    x = np.asarray(values, dtype=float)
    if spec == ".6g":
        out, slow = _general6(x)
    else:
        out, slow = _fixed(x, int(spec[1:-1]))
    bad = ~np.isfinite(x)
    if bad.any():  # nan, inf, -inf (format() drops the sign of a nan)
        for mask, word in ((np.isnan(x), b"nan"), (x == np.inf, b"inf"), (x == -np.inf, b"-inf")):
            out[mask] = _NUL
            out[mask, : len(word)] = np.frombuffer(word, np.uint8)
        slow = slow & ~bad
    if slow.any():  # by Python, as write() does
        idx = np.flatnonzero(slow)
        text = [format(float(v), spec).encode() for v in x[idx].tolist()]
        width = max(out.shape[1], max(len(b) for b in text))
        if width > out.shape[1]:
            out = np.hstack((out, np.zeros((len(out), width - out.shape[1]), np.uint8)))
        out[idx] = _NUL
        out[idx] = np.frombuffer(b"".join(b.ljust(width, b"\0") for b in text), np.uint8).reshape(
            len(idx), width
        )
    return out


def _strings(values: Any) -> np.ndarray:
    names, inv = np.unique(np.asarray(values, dtype=object).astype(str), return_inverse=True)
    table = np.array([s.encode("ascii") for s in names.tolist()], dtype=bytes)
    width = max(1, table.dtype.itemsize)
    m = np.frombuffer(table.astype(f"S{width}").tobytes(), np.uint8).reshape(len(names), width)
    return m[inv.ravel()]


_T3 = np.frombuffer("".join(f"{k:03d}" for k in range(1000)).encode(), np.uint8).reshape(1000, 3)
# The same table as 4-byte words (3 digits and a NUL): gathering one word a value is a 1-D take,
# about twice as fast as gathering 3-byte rows of _T3.
_T3W = np.ascontiguousarray(np.pad(_T3, ((0, 0), (0, 1)))).view(np.uint32).ravel()


def _three_digits(k: np.ndarray) -> np.ndarray:
    """The 3 ASCII digits of each of k (integers 0..999), a (len(k), 3) uint8 view."""
    return _T3W[k].view(np.uint8).reshape(len(k), 4)[:, :3]


def _digits(v: np.ndarray, out: np.ndarray) -> None:
    """The last ``out.shape[1]`` decimal digits of non-negative integers v, as ASCII, into
    out: three at a time from a table (one integer division a chunk)."""
    count = out.shape[1]
    end = count
    while end > 0:
        q = v // 1000
        chunk = _three_digits(v - q * 1000)
        start = max(end - 3, 0)
        out[:, start:end] = chunk[:, 3 - (end - start) :]
        end = start
        v = q


def _fixed_digits(ip: np.ndarray, neg: np.ndarray, fp: np.ndarray, dec: int) -> np.ndarray:
    """[sign][integer part without leading zeros][. and dec digits of fp], NUL-padded."""
    n = len(ip)
    width = len(str(int(ip.max()))) if n else 1
    out = np.empty((n, 1 + width + (dec + 1 if dec else 0)), np.uint8)
    out[:, 0] = np.where(neg, ord("-"), _NUL)
    ints = out[:, 1 : 1 + width]
    _digits(ip, ints)
    if width > 1:
        p = np.int64(10) ** np.arange(width - 1, 0, -1, dtype=np.int64)
        lead = ip[:, None] < p[None, :]  # leading zeros; the units digit stays
        ints[:, :-1][lead] = _NUL
    if dec:
        out[:, 1 + width] = ord(".")
        _digits(fp, out[:, 2 + width :])
    return out


def _fixed(x: np.ndarray, dec: int) -> tuple[np.ndarray, np.ndarray]:
    """format(v, f".{dec}f") as a byte matrix, and where Python must do it."""
    a = np.abs(x)
    fast = np.isfinite(a) & (a < 2.0**52)
    a = np.where(fast, a, 0.0)
    ip = np.floor(a)
    p = (a - ip) * _POW10[dec]  # a - ip is exact; one rounding
    fp = np.rint(p)
    fast &= np.abs(p - np.floor(p) - 0.5) > _TIE_MARGIN
    carry = fp >= _POW10[dec]
    ip = ip + carry
    fp = np.where(carry, 0.0, fp)
    out = _fixed_digits(ip.astype(np.int64), np.signbit(x), fp.astype(np.int64), dec)
    return out, ~fast


# .6g by templates: each value's text is a gather from its own source bytes S (the six digits,
# its sign, its exponent's sign and digits, and constants) by one of _G6_TEMPLATES rows, chosen
# by the decimal exponent X and the position L of the last non-zero digit.
_S_DIG, _S_SIGN, _S_ZERO, _S_DOT, _S_E, _S_ESIGN, _S_ED, _S_NUL = 0, 6, 7, 8, 9, 10, 11, 13
_G6_WIDTH = 12  # "-1.23457e-05"


def _g6_templates() -> np.ndarray:
    rows = []
    for x in range(-4, 6):  # fixed notation
        for last in range(6):
            if x >= 0:
                t = [_S_DIG + i for i in range(x + 1)]
                if last > x:
                    t += [_S_DOT] + [_S_DIG + i for i in range(x + 1, last + 1)]
            else:
                t = [_S_ZERO, _S_DOT] + [_S_ZERO] * (-x - 1) + [_S_DIG + i for i in range(last + 1)]
            rows.append([_S_SIGN, *t])
    for last in range(6):  # scientific: d[.ddddd]e+XX
        t = [_S_SIGN, _S_DIG]
        if last > 0:
            t += [_S_DOT] + [_S_DIG + i for i in range(1, last + 1)]
        rows.append(t + [_S_E, _S_ESIGN, _S_ED, _S_ED + 1])
    return np.array([r + [_S_NUL] * (_G6_WIDTH - len(r)) for r in rows], dtype=np.intp)


_G6_TEMPLATES = _g6_templates()
_TRAILING_ZEROS = np.zeros(1_000_000, np.uint8)  # of a 6-digit significand, filled on first use


def _trailing_zeros(d: np.ndarray) -> np.ndarray:
    if not _TRAILING_ZEROS[0]:
        for j in range(1, 6):
            _TRAILING_ZEROS[:: 10**j] = j
    return _TRAILING_ZEROS[d]


def _general6(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """format(v, ".6g") as a byte matrix, and where Python must do it."""
    n = len(x)
    a = np.abs(x)
    fast = np.isfinite(a) & (a >= 1e-15) & (a < 1e25)
    a = np.where(fast, a, 1.0)
    # decimal exponent from the binary one: floor(log10 a) or one less (the loop corrects it)
    e = np.floor((np.frexp(a)[1] - 1) * 0.30102999566398120).astype(np.int64)
    p = d = np.empty(0)
    for _ in range(3):  # the exponent estimate can be one off either way
        k = 5 - e
        p = np.where(k >= 0, a * _POW10[np.clip(k, 0, 22)], a / _POW10[np.clip(-k, 0, 22)])
        d = np.rint(p)
        fast &= np.abs(p - np.floor(p) - 0.5) > _TIE_MARGIN  # each rounding that decides
        hi, lo = d >= 1e6, d < 1e5
        if not (hi.any() or lo.any()):
            break
        e = e + hi - lo
    fast &= (d >= 1e5) & (d < 1e6)
    di = np.where(fast, d, 1e5).astype(np.int64)
    last = 5 - _trailing_zeros(di).astype(np.int64)
    sci = (e < -4) | (e >= 6)
    tid = np.where(sci, 60 + last, (np.clip(e, -4, 5) + 4) * 6 + last)
    src = np.empty((n, 14), np.uint8)
    q = di // 1000
    src[:, 0:3] = _three_digits(q)
    src[:, 3:6] = _three_digits(di - q * 1000)
    src[:, _S_SIGN] = np.where(np.signbit(x), ord("-"), _NUL)
    src[:, _S_ZERO] = ord("0")
    src[:, _S_DOT] = ord(".")
    src[:, _S_E] = ord("e")
    src[:, _S_ESIGN] = np.where(e < 0, ord("-"), ord("+"))
    src[:, _S_ED : _S_ED + 2] = _three_digits(np.clip(np.abs(e), 0, 99))[:, 1:]
    src[:, _S_NUL] = _NUL
    # row i's template indexes src's row i: one take from src's bytes (faster than
    # np.take_along_axis, which builds a second index array)
    idx = _G6_TEMPLATES[tid]
    idx += np.arange(0, n * src.shape[1], src.shape[1])[:, None]
    return src.ravel().take(idx), ~fast
