"""Missing samples: how many a time gap and the E2E alive counter say are missing before a sample.

Used by the diagnoser online (``_missing``, per sample), compiled (``diagd.diagnosis.stepkernel``)
and in batch (:func:`batch_gaps`), so all three see the same gaps. Time and counter must agree
before the model is run ahead; the rules, in order (q: the time since the latest sample in
sample times, ``n_time = round(q) - 1`` the samples that time says are missing, ``n_ctr =
(counter - previous - 1) mod 16`` those the counter says are missing):

1. ``n_time > COUNTER_TRUST_SAMPLES`` (the counter has wrapped twice and cannot tell): restart.
2. ``n_time >= 16`` and ``n_time = n_ctr`` modulo 16: ``n_time`` (a restart beyond max_gap).
3. the same counter again with no time gap (``n_ctr = 15, n_time = 0``): a repeated sample,
   nothing missing (only a stream faster than 16x real time that lost exactly 15 looks the same).
4. no usable time (duplicated, backward or non-finite stamps): taken as consecutive, nothing
   missing (a frame that arrives after a later one has a counter that went back: not 14 lost).
5. a step shorter than ``FAST_STEP`` sample times, which no real-time schedule makes (a stream
   replayed or generated faster than real time, the demo; or a second sender's frame): time
   cannot judge, the counter's word; but a jump to counter 0 is an ECU restart: restart.
6. a counter back at 0 after a silence (``n_time >= RESTART_SILENCE``, 4 samples: 0.1 s, longer
   than the losses of a busy bus) where it does not simply continue (``n_ctr != 0``): the ECU
   restarted (its counter began again at 0, e.g. ``virtual-ecu run --loop`` between loops):
   restart. A 0 that continues a 15 after a silence is a stalled sender's next frame as often
   as a restart (1 stall in 16 lands there: measured in an emulated VM, where the restarts it
   caused hid a sensor fault); it is taken as frames late (rule 8), and the session tells the
   two apart by the next sample (:class:`diagd.runtime.session.SequenceWatch`).
7. time and counter agree, within one sample (the jitter) and both saying whether anything is
   missing: ``n_ctr``, the exact count (0 for the next sample, or a frame a little late).
8. a jump on a frame that comes on time (``n_time = 0``) is a counter glitch (the decoder counts
   it as a ``counter_jump``): nothing missing, the sample is the next one; a gap that time shows
   and the counter does not (``n_ctr = 0``) is frames late, a sender that stalled and then sent
   what it held (measured in an emulated VM): the counter's word, nothing missing.
9. anything else is a restart: a jump to counter 0 on time, or a counter counting other than
   time allows. Nothing tells which is right, and a restart costs a warm-up, never a false
   alarm.

Restart means ``max_gap + 1``: the model starts again from this sample. Rules 5 to 9 need time
moving forward (rule 4 first), so a restart is never at a time before the latest one (the batch
measures time from that latest one across a restart, as ``step`` does).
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
# A step shorter than this many sample times comes from no real-time schedule (jitter is a few
# ms of 20): the stream runs faster than real time (or a second sender sent the frame).
FAST_STEP = 0.75
# A silence of this many samples or more, after which the counter is back at 0: an ECU restart.
RESTART_SILENCE = 4


def _reconcile(q: float, n_time: int, n_ctr: int, counter: int, max_gap: int) -> int:
    """Missing samples from the time gap (q sample times, 0 when unusable; n_time by time) and
    the counter gap n_ctr before a sample with alive counter ``counter`` (module docstring)."""
    restart = max_gap + 1
    if n_time > COUNTER_TRUST_SAMPLES:
        return restart
    if n_time >= COUNTER_MODULUS and (n_time - n_ctr) % COUNTER_MODULUS == 0:
        return n_time
    if n_time == 0 and n_ctr == COUNTER_MODULUS - 1:
        return 0  # a repeated sample
    if not q > 0.0:
        return 0  # no usable time: taken as consecutive
    if q < FAST_STEP:
        return restart if counter == 0 and n_ctr else n_ctr
    if counter == 0 and n_ctr and n_time >= RESTART_SILENCE:
        return restart  # a counter back at 0 after a silence: the ECU restarted
    if abs(n_time - n_ctr) <= 1 and (n_time >= 1 or n_ctr == 0):
        return n_ctr
    if n_time == 0 and counter != 0:
        return 0  # a counter glitch
    if n_ctr == 0:
        return 0  # frames late (a stalled sender's, queued): the counter's word, nothing lost
    return restart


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
    the (re)start (``Diagnoser._missing``, the module docstring); max_gap + 1 = restart."""
    if last_t is None or not math.isfinite(t):
        return 0
    dt = t - last_t
    if counter is None or last_c is None:
        return _time_gap(dt, sample_time_s, max_gap)
    n_time = _time_gap(dt, sample_time_s, 1 << 40)
    q = dt / sample_time_s if dt > 0.0 and math.isfinite(dt) else 0.0
    n_ctr = (int(counter) - last_c - 1) % COUNTER_MODULUS
    return _reconcile(q, n_time, n_ctr, int(counter), max_gap)


def batch_gaps(
    tv: np.ndarray, cv: np.ndarray | None, sample_time_s: float, max_gap: int
) -> np.ndarray:
    """Missing samples before each of the diagnosed samples at times tv (one start), with
    alive counters cv (or None), as the online diagnoser sees them (latest finite time so far
    as the reference, the previous diagnosed sample's counter); max_gap + 1 = restart. The
    rules of :func:`_reconcile`, over the whole batch at once (the last applies first)."""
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
    zero = c == 0
    agree = (np.abs(exact - n_ctr) <= 1) & ((exact >= 1) | (n_ctr == 0))
    late = n_ctr == 0  # 8: a gap the counter does not show, frames late
    out = np.where(agree, n_ctr, np.where(((exact == 0) & ~zero) | late, 0, cap))  # 7-9
    restarted = zero & (n_ctr > 0) & (exact >= RESTART_SILENCE)
    out = np.where(restarted, cap, out)  # 6: back at 0 after a silence
    out = np.where(q < FAST_STEP, np.where(zero & (n_ctr > 0), cap, n_ctr), out)  # 5
    out = np.where(ok, out, 0)  # 4
    out = np.where((exact == 0) & (n_ctr == m - 1), 0, out)  # 3: a repeat
    out = np.where((exact >= m) & ((exact - n_ctr) % m == 0), exact, out)  # 2
    out = np.where(exact > COUNTER_TRUST_SAMPLES, cap, out)  # 1
    # no time of its own, or none before it: taken as consecutive (as missing_before does)
    out = np.where(np.isfinite(tv) & (prev > -np.inf), out, 0)
    out[0] = 0
    return out
