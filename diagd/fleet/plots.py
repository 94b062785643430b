"""``diagd fleet-report``'s figures: DTCs per vehicle, residual drift over time, vehicles x faults.

Inputs are the plain data of :mod:`diagd.fleet.summary`; each ``*_figure`` returns a
``matplotlib.figure.Figure`` on the Agg canvas (no pyplot), saved as a palette PNG by
:func:`diagd.views.plots.save`. A fleet of hundreds of vehicles does not fit one axis: the
figures show the ``limit`` vehicles with the most confirmed DTCs (or the highest latest
threshold share) and say how many are left out.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from diagd.fleet.summary import share_name
from diagd.views.plots import FAULT_COLOURS, THRESHOLD_COLOUR, require_matplotlib

DPI = 100


def _figure(width_in: float, height_in: float):
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _left_out(fig, shown: int, total: int, what: str) -> None:
    if total > shown:
        fig.text(0.99, 0.005, f"{shown} of {total} {what} shown", ha="right", fontsize=7)


def dtcs_figure(conf: dict[str, dict[str, dict[str, Any]]], limit: int = 40):
    """Stacked bars: per vehicle, the logs in which each code was confirmed."""
    order = sorted(conf, key=lambda v: (-sum(d["logs"] for d in conf[v].values()), v))
    shown = order[:limit][::-1]
    codes = sorted({c for v in shown for c in conf[v]})
    fig = _figure(8, max(2.5, 0.28 * len(shown) + 1.4))
    ax = fig.add_subplot()
    left = np.zeros(len(shown))
    for k, code in enumerate(codes):
        n = np.array([conf[v].get(code, {}).get("logs", 0) for v in shown], dtype=float)
        fault = next((conf[v][code]["fault"] for v in shown if code in conf[v]), None)
        colour = FAULT_COLOURS.get(fault or "", f"C{k % 10}")
        ax.barh(shown, n, left=left, color=colour, label=f"{code} ({fault or '?'})")
        left += n
    ax.set_xlabel("logs with the DTC confirmed")
    if not shown:
        ax.text(0.5, 0.5, "no confirmed DTCs", ha="center", va="center", transform=ax.transAxes)
    else:
        ax.legend(fontsize=8, loc="lower right")
    ax.set_title("Confirmed DTCs per vehicle", fontsize=10)
    _left_out(fig, len(shown), len(order), "vehicles with DTCs")
    return fig


def drift_figure(
    shares: dict[str, list[dict[str, Any]]], drifting: list[dict[str, Any]], limit: int = 12
):
    """Per vehicle, each log's median p99 share of the nearest threshold (``max_share``) over
    time (over the log's number where some log has relative time stamps only); drifting
    vehicles first and drawn thick."""
    drift = {d["vehicle"]: d for d in drifting}
    order = sorted(
        shares,
        key=lambda v: (v not in drift, -(shares[v][-1]["max_share"] or 0.0), v),
    )
    shown = order[:limit]
    absolute = all(r["time"] is not None for v in shown for r in shares[v])
    fig = _figure(8, 4.2)
    ax = fig.add_subplot()
    for k, v in enumerate(shown):
        rows = shares[v]
        x = [r["time"] for r in rows] if absolute else list(range(1, len(rows) + 1))
        y = [np.nan if r["max_share"] is None else r["max_share"] for r in rows]
        label = v
        if v in drift:
            label += f" (drifting: {share_name(drift[v]['share'])})"
        lw = 2.2 if v in drift else 0.9
        ax.plot(x, y, marker="o", ms=3, lw=lw, color=f"C{k % 10}", label=label)
    ax.axhline(1.0, color=THRESHOLD_COLOUR, lw=1, ls="--", label="threshold")
    ax.set_ylabel("p99 residual / threshold\n(median over the log's minutes)")
    if absolute and shown:
        from matplotlib.dates import AutoDateLocator, ConciseDateFormatter

        loc = AutoDateLocator()
        ax.xaxis.set_major_locator(loc)
        ax.xaxis.set_major_formatter(ConciseDateFormatter(loc))
        ax.set_xlabel("first frame of the log (UTC)")
    else:
        ax.set_xlabel("log of the vehicle, in order")
    ax.set_ylim(bottom=0, top=max(1.1, ax.get_ylim()[1]))
    ax.legend(fontsize=7, loc="upper left", ncol=2)
    ax.set_title("Residual drift per vehicle", fontsize=10)
    _left_out(fig, len(shown), len(order), "vehicles")
    return fig


def heatmap_figure(vehicles: list[str], faults: list[str], counts: np.ndarray, limit: int = 60):
    """Vehicles x faults: logs with a confirmed DTC of that fault."""
    order: list[int] = (
        np.argsort(-counts.sum(axis=1), kind="stable")[:limit].tolist() if len(vehicles) else []
    )
    rows = [vehicles[i] for i in order]
    m = counts[order] if len(vehicles) else np.zeros((0, len(faults)))
    fig = _figure(max(5.0, 0.9 * len(faults) + 2.5), max(2.5, 0.26 * len(rows) + 1.6))
    ax = fig.add_subplot()
    top = max(int(m.max()) if m.size else 0, 1)
    shown = m if len(rows) else np.zeros((1, len(faults)))
    im = ax.imshow(shown, cmap="Reds", aspect="auto", vmin=0, vmax=top)
    labels = [f.replace("_", " ") for f in faults]
    ax.set_xticks(range(len(faults)), labels, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    for i in range(len(rows)):
        for j in range(len(faults)):
            if m[i, j]:
                ink = "white" if m[i, j] > top / 2 else "black"
                ax.text(j, i, str(int(m[i, j])), ha="center", va="center", fontsize=7, color=ink)
    fig.colorbar(im, ax=ax, shrink=0.8).set_label("logs with the DTC confirmed")
    ax.set_title("Vehicles x faults", fontsize=10)
    _left_out(fig, len(rows), len(vehicles), "vehicles")
    return fig
