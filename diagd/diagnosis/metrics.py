"""Scores of a diagnosed run against its ground truth (per-sample, LiU-ICE / DX'25 style).

* TDR (true detection rate): detected faulty samples / faulty samples.
* FAR (false alarm rate): detected fault-free samples / fault-free samples. ``far_settled``
  also leaves out the ``settle_samples`` after each fault ends, where a component fault's effect
  on the engine (speed, with a time constant of seconds) and the filters are still decaying.
* Isolation accuracy: detected faulty samples isolated to the true fault / detected faulty
  samples (unisolated detections count as wrong).
* Detection delay per fault event: time from the event's first sample to its first detected
  sample (None = missed).
* Confusion matrix 5x5: rows injected fault, columns isolated fault, over detected faulty
  samples (FAULTS order); ``unisolated`` counts detected-but-unisolated samples per row.
* Free-running MAE per channel (scaled, as the paper's Table 2) over fault-free samples.
Warm-up samples are left out of every score.
"""

from __future__ import annotations

import numpy as np

from diagd.schema import CHANNELS, FAULTS, NO_FAULT, SAMPLE_TIME_S


def fault_events(labels) -> list[tuple[str, int, int]]:
    """(kind, start, stop) for each run of equal non-"none" labels."""
    labels = np.asarray(labels, dtype=object)
    out = []
    k, n = 0, len(labels)
    while k < n:
        if labels[k] != NO_FAULT:
            j = k
            while j < n and labels[j] == labels[k]:
                j += 1
            out.append((str(labels[k]), k, j))
            k = j
        else:
            k += 1
    return out


EPISODE_GAP = 25  # samples (0.5 s at 20 ms): detections closer than this are one episode


def detection_episodes(detected: np.ndarray, gap: int = EPISODE_GAP) -> int:
    """Detection episodes in a boolean per-sample series: detections less than ``gap``
    samples apart are one (a false alarm is one episode, however many samples it lasts)."""
    idx = np.flatnonzero(detected)
    return 0 if len(idx) == 0 else 1 + int((np.diff(idx) >= gap).sum())


def score(verdicts, labels, magnitudes=None, settle_samples: int = 150) -> dict:
    """All scores of VerdictArrays ``verdicts`` against per-sample ``labels``; JSON-ready dict."""
    labels = np.asarray(labels, dtype=object)
    n = len(labels)
    if len(verdicts) != n:
        raise ValueError(f"{len(verdicts)} verdicts but {n} truth rows")
    valid = ~np.asarray(verdicts.warming_up, dtype=bool)
    det = np.asarray(verdicts.detected, dtype=bool)
    fault = np.asarray(verdicts.fault, dtype=object)
    faulty = (labels != NO_FAULT) & valid
    clean = (labels == NO_FAULT) & valid
    settled = clean.copy()
    for _, _, stop in fault_events(labels):
        settled[stop : stop + settle_samples] = False

    def rate(num, den):
        return float(num.sum() / den.sum()) if den.sum() else None

    tdr = rate(det & faulty, faulty)
    far = rate(det & clean, clean)
    far_settled = rate(det & settled, settled)
    correct = det & faulty & (fault == labels)
    iso = rate(correct, det & faulty)

    conf = np.zeros((len(FAULTS), len(FAULTS)), dtype=int)
    unisolated = np.zeros(len(FAULTS), dtype=int)
    for i, f in enumerate(FAULTS):
        rows = det & faulty & (labels == f)
        for j, g in enumerate(FAULTS):
            conf[i, j] = int((rows & (fault == g)).sum())
        unisolated[i] = int((rows & (fault == NO_FAULT)).sum())

    dt = float(np.median(np.diff(verdicts.time_s))) if n > 1 else SAMPLE_TIME_S
    events = []
    for kind, a, b in fault_events(labels):
        hit = np.flatnonzero(det[a:b] & valid[a:b])
        iso_hit = np.flatnonzero((fault[a:b] == kind) & valid[a:b])
        ev = {
            "fault": kind,
            "start": a,
            "stop": b,
            "magnitude": None if magnitudes is None else float(np.asarray(magnitudes)[a]),
            "detected": bool(len(hit)),
            "delay_s": float(hit[0] * dt) if len(hit) else None,
            "isolation_delay_s": float(iso_hit[0] * dt) if len(iso_hit) else None,
            "tdr": float(det[a:b][valid[a:b]].mean()) if valid[a:b].any() else None,
            "isolation": float((fault[a:b] == kind)[det[a:b] & valid[a:b]].mean())
            if len(hit)
            else None,
        }
        events.append(ev)

    # false-alarm episodes on the settled fault-free samples, per hour of them
    episodes = detection_episodes(np.where(settled, det, False))
    hours = float(settled.sum()) * dt / 3600.0
    res = np.abs(np.asarray(verdicts.raw_residuals))
    mae = res[clean].mean(0) if clean.any() else np.full(3, np.nan)
    return {
        "samples": n,
        "faulty_samples": int(faulty.sum()),
        "fault_free_samples": int(clean.sum()),
        "tdr": tdr,
        "far": far,
        "far_settled": far_settled,
        "settle_samples": settle_samples,
        "false_alarms": int((det & clean).sum()),
        "false_alarm_episodes": episodes,
        "false_alarm_episodes_per_hour": episodes / hours if hours > 0 else None,
        "isolation_accuracy": iso,
        "mae": {c: float(m) for c, m in zip(CHANNELS, mae, strict=True)},
        "events": events,
        "confusion": {
            "faults": list(FAULTS),
            "matrix": conf.tolist(),
            "unisolated": unisolated.tolist(),
        },
    }


def format_report(s: dict) -> str:
    """Human-readable text of a ``score`` dict."""

    def f(v, fmt="{:.4f}"):
        return "n/a" if v is None else fmt.format(v)

    lines = [
        "free-running MAE (scaled, fault-free samples): "
        + ", ".join(f"{c} {s['mae'][c]:.4f}" for c in CHANNELS),
        f"true detection rate (per sample): {f(s['tdr'])}  ({s['faulty_samples']} faulty samples)",
        f"false alarm rate (per sample):    {f(s['far'], '{:.5f}')}  ({s['false_alarms']} of "
        f"{s['fault_free_samples']} fault-free samples); excluding {s['settle_samples']} samples "
        f"after each fault: {f(s['far_settled'], '{:.5f}')}",
        f"false alarm episodes (settled fault-free samples): {s['false_alarm_episodes']}, "
        f"{f(s['false_alarm_episodes_per_hour'], '{:.2f}')} per hour",
        f"isolation accuracy (detected faulty samples): {f(s['isolation_accuracy'])}",
        "fault events:",
    ]
    for ev in s["events"]:
        mag = "" if ev["magnitude"] is None else f" m={ev['magnitude']:.2f}"
        lines.append(
            f"  {ev['fault']:<13s}{mag} samples {ev['start']}-{ev['stop'] - 1}: "
            + (
                f"detected after {ev['delay_s']:.2f} s, isolated after {f(ev['isolation_delay_s'], '{:.2f}')} s, "
                f"TDR {ev['tdr']:.3f}, isolation {f(ev['isolation'], '{:.3f}')}"
                if ev["detected"]
                else "MISSED"
            )
        )
    names = s["confusion"]["faults"]
    w = max(len(x) for x in names)
    lines.append("confusion matrix (rows injected, columns isolated; detected faulty samples):")
    lines.append(" " * (w + 2) + " ".join(f"{x[:8]:>8s}" for x in names) + "  unisol.")
    for name, row, un in zip(
        names, s["confusion"]["matrix"], s["confusion"]["unisolated"], strict=True
    ):
        lines.append(f"  {name:<{w}s}" + " ".join(f"{v:8d}" for v in row) + f" {un:8d}")
    return "\n".join(lines)
