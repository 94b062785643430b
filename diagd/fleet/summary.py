"""What RESULTS says about the fleet: confirmed DTCs per vehicle, top codes, drifting vehicles.

Everything is computed from the latest row of each log (:meth:`ResultStore.current_logs`), so
a resumed run and a single run give the same summary.

Drift: per log, the median over its minutes of each threshold share (``<channel>_share_hi``,
``_share_lo``, ``combined_share``: the minute's p99 as a fraction of the threshold); per vehicle
and share, a straight line through the logs in time order. A vehicle *drifts* on a share when
it has at least ``DRIFT_MIN_LOGS`` logs, the line rises by at least ``DRIFT_MIN_RISE`` (0.3 of
the threshold) from its first log to its last and ends at ``DRIFT_NEAR`` (0.6) of it or above,
and the logs follow the line (correlation at least ``DRIFT_MIN_R``): residuals creeping toward
a threshold before any DTC sets. (Healthy logs of one vehicle scatter by about 0.1 of the
threshold from log to log, which these margins leave alone.)
"""

from __future__ import annotations

from collections import Counter, defaultdict
from datetime import datetime
from typing import Any

import numpy as np
import pyarrow.compute as pc

from diagd.fleet.minutes import SHARE_COLUMNS
from diagd.fleet.store import ResultStore
from diagd.schema import FAULTS

DRIFT_MIN_LOGS = 3
DRIFT_MIN_RISE = 0.3
DRIFT_NEAR = 0.6
DRIFT_MIN_R = 0.7


def _when(t: datetime | None, path: str, elapsed: float | None) -> str:
    if t is not None:
        return t.strftime("%Y-%m-%d %H:%M:%S UTC")
    return f"{path} +{elapsed or 0.0:.1f} s"


def confirmed(store: ResultStore) -> dict[str, dict[str, dict[str, Any]]]:
    """vehicle -> code -> {fault, logs (with it confirmed), since (first confirmation), ...}."""
    logs = store.current_logs(["vehicle", "path", "sha256", "confirmed", "error"])
    ok = logs.filter(pc.is_null(logs.column("error")))
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    current = set()
    for v, sha, codes in zip(
        *(ok.column(c).to_pylist() for c in ("vehicle", "sha256", "confirmed")),
        strict=True,
    ):
        current.add(sha)
        for code in codes or ():
            d = out[v].setdefault(code, {"logs": 0, "fault": None, "since": None, "t": None})
            d["logs"] += 1
    ev = store.read("dtc_events", ["vehicle", "path", "sha256", "code", "fault", "what", "time",
                                   "elapsed_s"])  # fmt: skip
    if ev.num_rows:  # only the changes that confirmed a DTC
        what = ev.column("what")
        hit = pc.equal(pc.list_flatten(what), "confirmed")
        ev = ev.take(pc.unique(pc.filter(pc.list_parent_indices(what), hit)))
    for r in ev.to_pylist():
        if r["sha256"] not in current:
            continue
        found = out.get(r["vehicle"], {}).get(r["code"])
        if found is None:
            continue
        d = found
        d["fault"] = r["fault"]
        key = (r["time"] is None, r["time"] or datetime.min, r["path"])
        if d["t"] is None or key < d["t"]:
            d["t"] = key
            d["since"] = _when(r["time"], r["path"], r["elapsed_s"])
    return {v: {c: {k: x for k, x in d.items() if k != "t"} for c, d in codes.items()}
            for v, codes in sorted(out.items())}  # fmt: skip


def top_codes(conf: dict[str, dict[str, dict[str, Any]]], n: int = 5) -> list[tuple[str, int, int]]:
    """(code, vehicles, logs) of the most widespread confirmed codes."""
    vehicles: Counter = Counter()
    logs: Counter = Counter()
    for codes in conf.values():
        for code, d in codes.items():
            vehicles[code] += 1
            logs[code] += d["logs"]
    return [(c, k, logs[c]) for c, k in vehicles.most_common(n)]


def log_shares(store: ResultStore) -> dict[str, list[dict[str, Any]]]:
    """vehicle -> its diagnosed logs in time order, each with the median of every share over
    its minutes (``SHARE_COLUMNS``) and ``max_share``."""
    logs = store.current_logs(["vehicle", "path", "sha256", "first_frame", "error"])
    logs = logs.filter(pc.is_null(logs.column("error")))
    res = store.read("residuals", ["sha256", *SHARE_COLUMNS, "max_share"])
    if res.num_rows == 0 or logs.num_rows == 0:
        return {}
    cols = [*SHARE_COLUMNS, "max_share"]
    agg = res.group_by("sha256").aggregate([(c, "approximate_median") for c in cols])
    med = {
        sha: dict(zip(cols, vals, strict=True))
        for sha, *vals in zip(
            agg.column("sha256").to_pylist(),
            *(agg.column(f"{c}_approximate_median").to_pylist() for c in cols),
            strict=True,
        )
    }
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for v, path, sha, t in zip(
        *(logs.column(c).to_pylist() for c in ("vehicle", "path", "sha256", "first_frame")),
        strict=True,
    ):
        if sha in med:
            out[v].append({"path": path, "time": t, **med[sha]})
    for rows in out.values():
        rows.sort(key=lambda r: (r["time"] is None, r["time"] or datetime.min, r["path"]))
    return dict(sorted(out.items()))


def drifting(shares: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Vehicles whose share of a threshold rises over their logs (module docstring), the
    steepest share of each, steepest vehicles first."""
    out = []
    for v, rows in shares.items():
        if len(rows) < DRIFT_MIN_LOGS:
            continue
        if all(r["time"] is not None for r in rows):  # days since the first log
            x = np.array([(r["time"] - rows[0]["time"]).total_seconds() / 86400 for r in rows])
        else:  # relative time stamps somewhere: the logs' order
            x = np.arange(len(rows), dtype=float)
        best: dict[str, Any] | None = None
        for col in SHARE_COLUMNS:
            y = np.array([np.nan if r[col] is None else r[col] for r in rows], dtype=float)
            ok = np.isfinite(y)
            if ok.sum() < DRIFT_MIN_LOGS or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
                continue
            slope, icpt = np.polyfit(x[ok], y[ok], 1)
            r = float(np.corrcoef(x[ok], y[ok])[0, 1])
            first, last = icpt + slope * x[ok][0], icpt + slope * x[ok][-1]
            rise = float(last - first)
            if (
                rise >= DRIFT_MIN_RISE
                and last >= DRIFT_NEAR
                and r >= DRIFT_MIN_R
                and (best is None or rise > best["rise"])
            ):
                best = {"vehicle": v, "share": col, "first": float(y[ok][0]),
                        "last": float(y[ok][-1]), "rise": rise, "r": r, "logs": int(ok.sum())}  # fmt: skip
        if best is not None:
            out.append(best)
    return sorted(out, key=lambda d: -d["rise"])


def fault_matrix(
    conf: dict[str, dict[str, dict[str, Any]]], vehicles: list[str] | None = None
) -> tuple[list[str], list[str], np.ndarray]:
    """(vehicles, faults, logs with a confirmed DTC of that fault) for the heat map; faults are
    FAULTS then any other DTC kind seen (communication, frames). ``vehicles``: every vehicle
    to show (default: those with a confirmed DTC)."""
    kinds = list(FAULTS)
    for codes in conf.values():
        for d in codes.values():
            k = d["fault"] or "unknown"
            if k not in kinds:
                kinds.append(k)
    vehicles = sorted(set(vehicles or ()) | set(conf))
    m = np.zeros((len(vehicles), len(kinds)), dtype=int)
    for i, v in enumerate(vehicles):
        for d in conf.get(v, {}).values():
            m[i, kinds.index(d["fault"] or "unknown")] += d["logs"]
    return vehicles, kinds, m


def summarize(store: ResultStore) -> dict[str, Any]:
    """The whole summary as plain data (``diagd fleet --json`` prints it)."""
    logs = store.current_logs(["vehicle", "error", "frames", "samples"])
    err = logs.column("error").to_pylist()
    failed = sum(1 for e in err if e and not e.startswith("duplicate: "))
    conf = confirmed(store)
    shares = log_shares(store)
    return {
        "logs": logs.num_rows,
        "failed": failed,
        "vehicles": len(set(logs.column("vehicle").to_pylist()) - {None, ""}),
        "frames": int(pc.sum(logs.column("frames")).as_py() or 0),
        "samples": int(pc.sum(logs.column("samples")).as_py() or 0),
        "confirmed": conf,
        "top_codes": [{"code": c, "vehicles": k, "logs": n} for c, k, n in top_codes(conf)],
        "drifting": drifting(shares),
    }


def share_name(col: str) -> str:
    """``pressure_share_hi`` -> ``pressure (high side)``."""
    if col == "combined_share":
        return "combined residual"
    ch, _, side = col.partition("_share_")
    return f"{ch} ({'high' if side == 'hi' else 'low'} side)"


def summary_lines(s: dict[str, Any], max_vehicles: int = 20) -> list[str]:
    """The summary for people."""
    lines = [
        f"RESULTS: {s['logs']} log(s) of {s['vehicles']} vehicle(s), {s['frames']:,} frames, "
        f"{s['failed']} failed"
    ]
    conf = s["confirmed"]
    lines.append(f"vehicles with confirmed DTCs: {len(conf)} of {s['vehicles']}")
    for v, codes in list(conf.items())[:max_vehicles]:
        parts = [f"{c} since {d['since']}" if d["since"] else c for c, d in codes.items()]
        lines.append(f"  {v}: " + "; ".join(parts))
    if len(conf) > max_vehicles:
        lines.append(f"  ... and {len(conf) - max_vehicles} more")
    if s["top_codes"]:
        lines.append(
            "top codes: "
            + ", ".join(
                f"{d['code']} ({d['vehicles']} vehicles, {d['logs']} logs)" for d in s["top_codes"]
            )  # fmt: skip
        )
    drift = s["drifting"]
    lines.append(f"vehicles drifting toward a threshold: {len(drift)}")
    for d in drift[:max_vehicles]:
        lines.append(
            f"  {d['vehicle']}: {share_name(d['share'])} p99 from {d['first']:.2f} to "
            f"{d['last']:.2f} of the threshold over {d['logs']} logs"
        )
    return lines
