"""Missing samples: how many a time gap and the E2E alive counter say are missing before a sample.

Used by the diagnoser online (``_missing``, per sample) and in batch (:func:`batch_gaps`), so
both see the same gaps (rules in ``diagd.diagnosis.pipeline``'s docstring): time decides for
gaps of ``COUNTER_MODULUS`` samples or more, and only where it agrees with the counter modulo
16; the counter decides shorter ones; beyond ``COUNTER_TRUST_SAMPLES`` the model restarts.
"""

from __future__ import annotations

import math

import numpy as np


def _time_gap(dt: float, sample_time_s: float, max_gap: int) -> int:
    """Samples missing in a time gap dt (s); max_gap + 1 for anything longer than bridgeable."""
    if not (dt > 0.0 and math.isfinite(dt)):
        return 0  # duplicated or backward time stamps: taken as consecutive
    q = dt / sample_time_s
    if q > max_gap + 2:  # surely too long; also keeps round() finite
        return max_gap + 1
    return max(round(q) - 1, 0)


COUNTER_MODULUS = 16  # E2E profile 2 alive counter
# Longer than this (in time) is a restart even when the counter cannot confirm it: the counter
# has wrapped at least twice, so it can no longer tell how many samples are missing.
COUNTER_TRUST_SAMPLES = 2 * COUNTER_MODULUS


def _reconcile(n_time: int, n_ctr: int, max_gap: int) -> int:
    """Missing samples from the time gap and the counter gap (module docstring of _missing)."""
    if n_time > COUNTER_TRUST_SAMPLES:
        return max_gap + 1
    if n_time == 0 and n_ctr == COUNTER_MODULUS - 1:
        # The same counter again with no time gap: a repeated frame pair, not 15 lost samples.
        # (Only a stream faster than 16x real time that lost exactly 15 samples looks the same.)
        return 0
    if n_time >= COUNTER_MODULUS and (n_time - n_ctr) % COUNTER_MODULUS == 0:
        return n_time
    return n_ctr


def _counter_of(sample) -> int | None:
    """The sample's alive counter 0..15, or None when it has none (e.g. a simulation row)."""
    c = getattr(sample, "counter", None)
    if c is None:
        return None
    try:
        c = int(c)
    except (TypeError, ValueError):
        return None
    return c if 0 <= c <= 15 else None


def _counter_array(arrays, n: int) -> np.ndarray | None:
    """The alive counters of a batch (SampleArrays have them; simulation results do not)."""
    try:
        c = arrays["counter"] if isinstance(arrays, dict) else arrays.counter
    except (KeyError, AttributeError):
        return None
    c = np.asarray(c)
    if c.shape != (n,) or not np.issubdtype(c.dtype, np.integer):
        return None
    if len(c) and (c.min() < 0 or c.max() > 15):
        return None
    return c.astype(np.int64)


def missing_before(
    t: float,
    counter: int | None,
    last_t: float | None,
    last_c: int | None,
    sample_time_s: float,
    max_gap: int,
) -> int:
    """Samples missing before one at time t with alive counter ``counter`` (None: none), the
    previous diagnosed sample's counter ``last_c`` and the latest finite time ``last_t`` since
    the (re)start (``Diagnoser._missing``, ``pipeline``'s docstring); max_gap + 1 = restart."""
    if last_t is None or not math.isfinite(t):
        return 0
    dt = t - last_t
    if counter is None or last_c is None:
        return _time_gap(dt, sample_time_s, max_gap)
    n_time = _time_gap(dt, sample_time_s, 1 << 40)
    return _reconcile(n_time, (int(counter) - last_c - 1) % COUNTER_MODULUS, max_gap)


def batch_gaps(
    tv: np.ndarray, cv: np.ndarray | None, sample_time_s: float, max_gap: int
) -> np.ndarray:
    """Missing samples before each of the diagnosed samples at times tv (one start), with
    alive counters cv (or None), as the online diagnoser sees them (latest finite time so far
    as the reference, the previous diagnosed sample's counter); max_gap + 1 = restart."""
    if len(tv) == 0:
        return np.zeros(0, dtype=np.int64)
    tm = np.where(np.isfinite(tv), tv, -np.inf)
    prev = np.concatenate(([-np.inf], np.maximum.accumulate(tm)[:-1]))
    with np.errstate(invalid="ignore", over="ignore"):
        dt = tv - prev
        ok = np.isfinite(dt) & (dt > 0.0)
        q = np.where(ok, dt, 0.0) / sample_time_s
    cap = max_gap + 1
    miss = np.where(q > max_gap + 2, cap, np.maximum(np.rint(q) - 1.0, 0.0))
    n_time = np.where(ok, miss, 0.0).astype(np.int64)
    n_time[0] = 0  # the first row has no previous sample: it starts the model
    if cv is None:
        return n_time
    with np.errstate(invalid="ignore", over="ignore"):
        exact = np.where(ok, np.maximum(np.rint(np.minimum(q, 1e15)) - 1.0, 0.0), 0.0)
    exact = exact.astype(np.int64)
    c = np.asarray(cv, dtype=np.int64)
    n_ctr = np.zeros(len(c), dtype=np.int64)
    n_ctr[1:] = (c[1:] - c[:-1] - 1) % COUNTER_MODULUS
    m = COUNTER_MODULUS
    out = np.where((exact >= m) & ((exact - n_ctr) % m == 0), exact, n_ctr)
    out = np.where((exact == 0) & (n_ctr == m - 1), 0, out)  # a repeat (see _reconcile)
    out = np.where(exact > COUNTER_TRUST_SAMPLES, cap, out)
    out[0] = 0
    return out
