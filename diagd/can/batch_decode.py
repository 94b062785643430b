"""The batch decoder: an array of frames checked and paired with numpy, exactly as feed() would.

:meth:`diagd.can.decoder.FrameDecoder.decode_arrays` runs :func:`decode_arrays` on itself. The
steps, each over the whole batch:

1. :func:`_check_frames`: kind, ID, length, E2E CRC and plausibility per frame;
2. :func:`_pair_valid`: pairing over the sequence of frames that passed (the decoder's pending
   ECM_AirPath, if any, first);
3. :func:`_counter_continuity`: alive-counter jumps over the valid ECM_AirPath frames;
4. :func:`_make_samples`: the paired frames' values as :class:`SampleArrays`;
5. :func:`_fill_outcome` (if asked): what became of each frame;
6. :func:`_record_last_rejection`: ``last_rejection`` as feed() would have left it;
7. :func:`_carry_pending`: a trailing ECM_AirPath stays pending for the next batch.

The steps read and update the decoder's counters and pairing state (its ``state``, a
:class:`diagd.can.checks.DecoderState`), so batches and frame-by-frame feeding can be mixed; they
count for the whole batch themselves and set ``last_rejection`` / ``last_counter_jump`` with the
decoder's ``record_*`` and ``explain_rejection`` methods, which count nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from diagd.can.arrays import SampleArrays
from diagd.can.checks import (
    COUNTER_JUMP,
    DUPLICATE_WINDOW_S,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    OUTCOMES,
    DecoderStats,
    PendingAirPath,
    duplicate_detail,
    unpaired_actuation_detail,
)
from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID
from diagd.can.e2e import profile2_crc_array

_AIRPATH_FIELDS = ("map_kpa", "mat_degc", "speed_rpm")
_ACTUATION_FIELDS = ("throttle_deg", "fuel_gps")
_OUTCOME_CODE = {name: k for k, name in enumerate(OUTCOMES)}


class _Checked(NamedTuple):
    """The per-frame checks of a batch: masks over its n frames and the decoded values (the
    arrays are filled in place, the fields never rebound)."""

    is_ap: np.ndarray  # a standard-ID ECM_AirPath that is no error frame
    ok: np.ndarray  # passed every check
    bad_kind: np.ndarray
    bad_len: np.ndarray
    bad_crc: np.ndarray
    bad_range: np.ndarray
    values: dict[str, np.ndarray]  # field -> physical value per frame (0 where not decoded)
    dup_ap: np.ndarray  # a valid ECM_AirPath that repeats the last one (not in ``ok``)

    def bad_rows(self) -> np.ndarray:
        return np.flatnonzero(self.bad_kind | self.bad_len | self.bad_crc | self.bad_range)


class _Valid(NamedTuple):
    """The sequence of frames that passed the checks, in order; with a pending ECM_AirPath
    from before the batch it comes first (``off`` = 1) and has no row of its own."""

    idx: np.ndarray  # rows of the batch's valid frames
    ap: np.ndarray  # per element: an ECM_AirPath (else an ECM_Actuation)
    ctr: np.ndarray  # alive counter
    t: np.ndarray  # time, s
    off: int
    pending: PendingAirPath | None  # the decoder's pending ECM_AirPath at the batch's start
    pair: np.ndarray  # pair[k]: element k (AirPath) pairs with k + 1
    unpaired_ap: np.ndarray
    unpaired_act: np.ndarray
    trailing_pending: bool  # the last element is an ECM_AirPath still waiting
    dup_act: np.ndarray  # an ECM_Actuation that repeats the one before it

    @property
    def m(self) -> int:
        return int(self.ap.shape[0])


def decode_arrays(
    dec,
    ids,
    data,
    timestamps,
    *,
    lengths=None,
    flags=None,
    first_index: int | None = None,
    outcome: np.ndarray | None = None,
) -> tuple[SampleArrays, DecoderStats]:
    """:meth:`diagd.can.decoder.FrameDecoder.decode_arrays` of ``dec`` (see there)."""
    ids, data, t, lengths, flags = _as_arrays(ids, data, timestamps, lengths, flags)
    n = ids.shape[0]
    stats = dec.state.stats
    base = stats.frames if first_index is None else int(first_index)
    stats.frames += n
    checked = _check_frames(dec, ids, data, lengths, flags)
    _duplicate_airpaths(dec, checked, data, t)
    valid = _pair_valid(dec, checked, data, t)
    jump_at = _counter_continuity(dec, valid, t)
    samples, act_rows, ap_rows, from_pending = _make_samples(valid, checked, t, jump_at, base)
    stats.samples += len(samples)
    stats.accepted += 2 * len(samples)
    if outcome is not None:
        outcome[...] = _fill_outcome(n, checked, valid, act_rows, ap_rows, from_pending)
    _record_last_rejection(dec, checked, valid, ids, data, t, lengths, flags)
    _carry_pending(dec, valid, t, checked.values, jump_at, base)
    return samples, dec.stats


def _as_arrays(ids, data, timestamps, lengths, flags):
    """The batch's inputs as arrays of one shape; ValueError for data of the wrong size."""
    ids = np.asarray(ids, dtype=np.int64)
    n = ids.shape[0]
    data = np.ascontiguousarray(data, dtype=np.uint8)
    if data.shape != (n, 8):
        if data.size != 8 * n:
            raise ValueError(f"data must be ({n}, 8) bytes, got shape {data.shape}")
        data = data.reshape(n, 8)
    t = np.asarray(timestamps, dtype=np.float64).reshape(n)
    lengths = (
        np.full(n, 8, dtype=np.int64)
        if lengths is None
        else np.asarray(lengths, dtype=np.int64).reshape(n)
    )
    flags = np.zeros(n, dtype=np.int64) if flags is None else np.asarray(flags, np.int64).reshape(n)
    return ids, data, t, lengths, flags


def _check_frames(dec, ids, data, lengths, flags) -> _Checked:
    """Steps 1-6 of the decoder's checks on every frame; counts ignored and rejected frames."""
    n = ids.shape[0]
    stats = dec.state.stats
    is_error = (flags & FLAG_ERROR) != 0
    std = (flags & FLAG_EXTENDED) == 0
    is_ap = std & (ids == AIRPATH_ID) & ~is_error
    is_act = std & (ids == ACTUATION_ID) & ~is_error
    known = is_ap | is_act
    stats.ignored += int(np.count_nonzero(~known & ~is_error))
    bad_kind = is_error | (known & ((flags & (FLAG_REMOTE | FLAG_FD)) != 0))
    ok = known & ~bad_kind
    bad_len = ok & (lengths != 8)
    ok &= ~bad_len
    # CRC per message (data IDs differ)
    bad_crc = np.zeros(n, dtype=bool)
    bad_range = np.zeros(n, dtype=bool)
    values: dict[str, np.ndarray] = {}
    for layout, sel in ((dec.airpath, is_ap), (dec.actuation, is_act)):
        rows = np.flatnonzero(ok & sel)
        d = data[rows]
        crc = profile2_crc_array(d, layout.data_id)
        crc_ok = crc == d[:, 0]
        bad_crc[rows[~crc_ok]] = True
        rows, d = rows[crc_ok], d[crc_ok]
        raw = d.view(layout.np_dtype).reshape(-1)
        in_range = np.ones(rows.shape[0], dtype=bool)
        for s in layout.signals:
            v = raw[s.field].astype(np.float64) * s.scale + s.offset
            in_range &= (v >= s.low) & (v <= s.high)
            full = np.zeros(n, dtype=np.float64)
            full[rows] = v
            values[s.field] = full
        bad_range[rows[~in_range]] = True
    ok &= ~bad_crc & ~bad_range
    counts = {
        "kind": int(np.count_nonzero(bad_kind)),
        "length": int(np.count_nonzero(bad_len)),
        "crc": int(np.count_nonzero(bad_crc)),
        "range": int(np.count_nonzero(bad_range)),
    }
    reasons = dec.state.reasons
    for r, c in counts.items():
        reasons[r] += c
    return _Checked(is_ap, ok, bad_kind, bad_len, bad_crc, bad_range, values, np.zeros(n, bool))


def _duplicate_airpaths(dec, checked: _Checked, data, t) -> None:
    """Valid ECM_AirPaths with the last valid one's counter, less than DUPLICATE_WINDOW_S after
    it (duplicates included, as feed() compares): out of ``ok``, into ``dup_ap``; counted."""
    st = dec.state
    rows = np.flatnonzero(checked.ok & checked.is_ap)
    if rows.shape[0] == 0:
        return
    ctr = (data[rows, 1] & 0x0F).astype(np.int64)
    tt = t[rows]
    vals = np.column_stack([checked.values[f][rows] for f in _AIRPATH_FIELDS])
    la = st.last_airpath
    prev_c = np.concatenate(([-1 if la is None else la[1]], ctr[:-1]))
    prev_t = np.concatenate(([np.nan if la is None else la[0]], tt[:-1]))
    prev_v = np.vstack(([np.nan] * vals.shape[1] if la is None else la[2], vals[:-1]))
    with np.errstate(invalid="ignore"):
        dup = (ctr == prev_c) & (np.abs(tt - prev_t) < DUPLICATE_WINDOW_S)
    dup &= (vals == prev_v).all(axis=1)
    st.last_airpath = (float(tt[-1]), int(ctr[-1]), tuple(float(v) for v in vals[-1]))
    if dup.any():
        checked.dup_ap[rows[dup]] = True
        checked.ok[rows[dup]] = False
        st.reasons["duplicate"] += int(np.count_nonzero(dup))


def _pair_valid(dec, checked: _Checked, data, t) -> _Valid:
    """Pairing over the sequence of valid frames; counts the unpaired ones."""
    v_idx = np.flatnonzero(checked.ok)
    v_ap = checked.is_ap[v_idx]
    v_ctr = (data[v_idx, 1] & 0x0F).astype(np.int64)
    v_t = t[v_idx]
    pend = dec.state.pending
    off = 0
    if pend is not None:
        off = 1
        v_ap = np.concatenate([[True], v_ap])
        v_ctr = np.concatenate([[pend[1]], v_ctr])
        v_t = np.concatenate([[pend[0]], v_t])
    m = v_ap.shape[0]
    pair = np.zeros(m, dtype=bool)
    if m > 1:
        pair[:-1] = (
            v_ap[:-1]
            & ~v_ap[1:]
            & (v_ctr[:-1] == v_ctr[1:])
            & (np.abs(v_t[1:] - v_t[:-1]) <= dec.max_pair_gap_s)
        )
    paired_act = np.zeros(m, dtype=bool)
    paired_act[1:] = pair[:-1]
    trailing_pending = m > 0 and bool(v_ap[-1])
    unpaired_ap = v_ap & ~pair
    if trailing_pending:
        unpaired_ap[-1] = False
    unpaired_act = ~v_ap & ~paired_act
    # an Actuation right after the same Actuation (no AirPath between): a repeat, dropped
    st = dec.state
    last_act = st.last_actuation if pend is None else None
    act_v = np.column_stack([checked.values[f][v_idx] for f in _ACTUATION_FIELDS])
    if off:
        act_v = np.vstack((np.full(act_v.shape[1], np.nan), act_v))
    prev_act = np.concatenate(([last_act is not None], ~v_ap[:-1])) if m else np.zeros(0, bool)
    prev_c = np.concatenate(([-1 if last_act is None else last_act[0]], v_ctr[:-1]))[:m]
    first_v = np.full(act_v.shape[1], np.nan) if last_act is None else last_act[1]
    prev_v = np.vstack((first_v, act_v[:-1]))[:m]
    dup_act = unpaired_act & prev_act & (v_ctr == prev_c) & (act_v == prev_v).all(axis=1)
    unpaired_act &= ~dup_act
    if m:
        st.last_actuation = (
            None if v_ap[-1] else (int(v_ctr[-1]), tuple(float(v) for v in act_v[-1]))
        )
    st.reasons["unpaired"] += int(np.count_nonzero(unpaired_ap) + np.count_nonzero(unpaired_act))
    st.reasons["duplicate"] += int(np.count_nonzero(dup_act))
    return _Valid(
        v_idx, v_ap, v_ctr, v_t, off, pend, pair, unpaired_ap, unpaired_act, trailing_pending,
        dup_act,
    )  # fmt: skip


def _counter_continuity(dec, valid: _Valid, t) -> np.ndarray:
    """Alive-counter jumps over the valid AirPaths (after the last one seen before, if any).

    Counts them, records the last in ``dec.last_counter_jump``, moves ``dec.state.last_counter``
    on, and returns per element of the valid sequence whether it is an AirPath that jumped.
    """
    st = dec.state
    off = valid.off
    ap_pos = np.flatnonzero(valid.ap)
    ap_ctr = valid.ctr[ap_pos]
    prev = np.empty_like(ap_ctr)
    jump = np.zeros(ap_ctr.shape[0], dtype=bool)
    if ap_ctr.shape[0]:
        prev[1:] = ap_ctr[:-1]
        if off:  # the pending AirPath was already checked when it arrived
            jump[1:] = ap_ctr[1:] != (prev[1:] + 1) & 0x0F
        else:
            if st.last_counter is not None:
                prev[0] = st.last_counter
                jump[0] = ap_ctr[0] != (prev[0] + 1) & 0x0F
            jump[1:] = ap_ctr[1:] != (prev[1:] + 1) & 0x0F
    n_jumps = int(np.count_nonzero(jump))  # the pending AirPath's jump was counted before
    st.reasons[COUNTER_JUMP] += n_jumps
    if n_jumps:
        k = int(np.flatnonzero(jump)[-1])
        pos = int(ap_pos[k]) - off
        dec.record_counter_jump(AIRPATH_ID, float(t[valid.idx[pos]]), int(prev[k]), int(ap_ctr[k]))
    if ap_ctr.shape[0] and (ap_ctr.shape[0] > 1 or not off):
        st.last_counter = int(ap_ctr[-1])
    jump_at = np.zeros(valid.m, dtype=bool)
    jump_at[ap_pos] = jump
    if valid.pending is not None:  # off == 1: element 0 is the pending AirPath
        jump_at[0] = valid.pending[4]
    return jump_at


def _make_samples(valid: _Valid, checked: _Checked, t, jump_at, base: int):
    """The samples of the pairs, and the rows of their ECM_Actuation and ECM_AirPath frames
    (``from_pending``: the AirPath is the pending one, which has no row here)."""
    off, v_idx, values, pend = valid.off, valid.idx, checked.values, valid.pending
    ap_k = np.flatnonzero(valid.pair)  # positions in the valid sequence
    act_rows = v_idx[ap_k + 1 - off]
    ap_rows = v_idx[np.maximum(ap_k - off, 0)]  # row of AirPath when not the pending one
    from_pending = (ap_k == 0) & (off == 1)
    n_s = ap_k.shape[0]
    out = {
        "time_s": t[act_rows].copy(),
        "counter": valid.ctr[ap_k + 1].astype(np.uint8),
        "throttle_deg": values["throttle_deg"][act_rows],
        "fuel_gps": values["fuel_gps"][act_rows],
        "counter_jump": jump_at[ap_k],
        "frame_index": act_rows.astype(np.int64) + base,
    }
    for j, f in enumerate(_AIRPATH_FIELDS):
        col = values[f][ap_rows]
        if pend is not None and n_s and from_pending[0]:
            col[0] = pend[2][j]
        out[f] = col
    return SampleArrays(**out), act_rows, ap_rows, from_pending


def _fill_outcome(n: int, checked: _Checked, valid: _Valid, act_rows, ap_rows, from_pending):
    """Per frame of the batch, an index into OUTCOMES."""
    code = _OUTCOME_CODE
    off, m, v_idx = valid.off, valid.m, valid.idx
    oc = np.full(n, code["ignored"], dtype=np.int8)
    for reason, mask in (
        ("kind", checked.bad_kind),
        ("length", checked.bad_len),
        ("crc", checked.bad_crc),
        ("range", checked.bad_range),
    ):
        oc[mask] = code[reason]
    oc[act_rows] = code["sample"]
    oc[ap_rows[~from_pending]] = code["sample"]
    own = np.arange(m) >= off  # valid-sequence positions that are rows of this batch
    unpaired = (valid.unpaired_ap | valid.unpaired_act) & own
    oc[v_idx[np.flatnonzero(unpaired) - off]] = code["unpaired"]
    oc[checked.dup_ap] = code["duplicate"]
    oc[v_idx[np.flatnonzero(valid.dup_act & own) - off]] = code["duplicate"]
    if valid.trailing_pending and not (off and m == 1):
        oc[v_idx[m - 1 - off]] = code["pending"]
    return oc


def _record_last_rejection(dec, checked: _Checked, valid: _Valid, ids, data, t, lengths, flags):
    """``dec.last_rejection`` as feed() would have left it: the batch's last rejection in the
    order feed() records them (an unpaired AirPath when the next valid frame arrives). Counts
    nothing: the batch counted already."""
    off, v_idx = valid.off, valid.idx
    best_key, best = (-1, -1), None
    check_bad = checked.bad_rows()
    if check_bad.shape[0]:
        j = int(check_bad[-1])
        best_key, best = (j, 0), ("check", j)
    # (mask over the valid sequence, kind, the batch row at which feed() records it, sub-order)
    for mask, kind, shift, sub in (
        (valid.unpaired_ap, "ap", 1, 0),  # revealed by the next valid frame
        (valid.unpaired_act, "act", 0, 1),
        (valid.dup_act, "dup_act", 0, 1),
    ):
        found = np.flatnonzero(mask)
        if found.shape[0]:
            k = int(found[-1])
            key = (int(v_idx[k + shift - off]), sub)
            if key > best_key:
                best_key, best = key, (kind, k)
    dup_ap = np.flatnonzero(checked.dup_ap)  # rows of the batch (not in the valid sequence)
    if dup_ap.shape[0] and (int(dup_ap[-1]), 1) > best_key:
        best_key, best = (int(dup_ap[-1]), 1), ("dup_ap", int(dup_ap[-1]))
    if best is not None:
        kind, k = best
        if kind == "dup_ap":
            name = dec.airpath.name
            c = int(data[k, 1] & 0x0F)
            dec.record_rejection("duplicate", AIRPATH_ID, float(t[k]), duplicate_detail(name, c))
        elif kind == "dup_act":
            name, c = dec.actuation.name, int(valid.ctr[k])
            dec.record_rejection(
                "duplicate", ACTUATION_ID, float(valid.t[k]), duplicate_detail(name, c)
            )
        elif kind == "check":
            dec.explain_rejection(ids[k], data[k], t[k], int(lengths[k]), int(flags[k]))
        elif kind == "ap":
            dec.record_unpaired_airpath(float(valid.t[k]), int(valid.ctr[k]))
        else:
            dec.record_rejection(
                "unpaired",
                ACTUATION_ID,
                float(valid.t[k]),
                unpaired_actuation_detail(int(valid.ctr[k]), dec.max_pair_gap_s),
            )


def _carry_pending(dec, valid: _Valid, t, values, jump_at, base: int) -> None:
    """Keep a trailing ECM_AirPath pending for the next batch (or clear the pending one)."""
    st = dec.state
    off, m = valid.off, valid.m
    if valid.trailing_pending:
        if off and m == 1:
            pass  # still the same pending AirPath
        else:
            r = int(valid.idx[m - 1 - off])
            st.pending = (
                float(t[r]),
                int(valid.ctr[m - 1]),
                tuple(float(values[f][r]) for f in _AIRPATH_FIELDS),
                r + base,
                bool(jump_at[m - 1]),
            )
        st.stats.pending = 1
    else:
        st.pending = None
        st.stats.pending = 0


__all__ = ["decode_arrays"]
