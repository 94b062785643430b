"""Figures of a diagnosed run, like the paper's Figures 7 to 12 (``diagd report``).

Inputs are plain arrays (no files): the sample index, the filtered residuals and the combined
residual (scaled units: a fraction of the model's training range), the thresholds of the model
file, the classifier outputs (FAULTS order) and the per-sample truth labels. Each ``*_figure``
function returns a ``matplotlib.figure.Figure`` drawn on the Agg canvas; nothing touches pyplot,
so no GUI backend or global state is involved. matplotlib is imported only when a figure is
built: :func:`require_matplotlib` raises :class:`PlotUnavailable` with the install hint.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from diagd.diagnosis.metrics import fault_events
from diagd.errors import DiagdError
from diagd.schema import CHANNELS, FAULTS, NO_FAULT, SAMPLE_TIME_S

# Per-sample fault names ("none" or a FAULTS member): a sequence or a (object) array of them.
Labels = Sequence[str] | np.ndarray

INSTALL_HINT = "pip install 'diagd[plot]'"

# Human names for figure text (FAULTS order), with the DTC each fault sets.
FAULT_LABELS: dict[str, str] = {
    "speed_sensor": "speed sensor (P0336)",
    "map_sensor": "MAP sensor (P0106)",
    "mat_sensor": "MAT sensor (P0111)",
    "injector": "injector (P026C)",
    "air_leak": "air leak (P2279)",
}
FAULT_SHORT: dict[str, str] = {
    "speed_sensor": "speed",
    "map_sensor": "MAP",
    "mat_sensor": "MAT",
    "injector": "injector",
    "air_leak": "air leak",
}
CHANNEL_LABELS: dict[str, str] = {
    "speed": "crankshaft speed",
    "pressure": "manifold pressure",
    "temperature": "manifold temperature",
}
# One colour per fault window, the same in every figure (matplotlib's tab10, colour-blind safe-ish).
FAULT_COLOURS: dict[str, str] = {
    "speed_sensor": "#1f77b4",
    "map_sensor": "#ff7f0e",
    "mat_sensor": "#2ca02c",
    "injector": "#9467bd",
    "air_leak": "#8c564b",
}
THRESHOLD_COLOUR = "#d62728"
LINE_COLOUR = "#222222"
DPI = 100


class PlotUnavailable(DiagdError, RuntimeError):
    """matplotlib is not installed."""


def require_matplotlib():
    """Import matplotlib (lazily) or raise PlotUnavailable with the install hint."""
    try:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
        from matplotlib.figure import Figure  # noqa: F401
    except ImportError:
        raise PlotUnavailable(f"needs matplotlib: {INSTALL_HINT}") from None
    return matplotlib


def _figure(width_in: float, height_in: float):
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


# -- numerics (no drawing) ----------------------------------------------------------------------


def confusion_counts(truth: Labels, diagnosed: Labels) -> np.ndarray:
    """Per-sample confusion over fault-present samples: (5, 6) counts.

    Rows: injected fault (FAULTS order). Columns: diagnosed fault (FAULTS order) then "none"
    (not detected, or detected but not isolated). Fault-free samples are not counted.
    """
    t = np.asarray(truth, dtype=object)
    d = np.asarray(diagnosed, dtype=object)
    if t.shape != d.shape:
        raise ValueError(f"{len(t)} truth labels but {len(d)} diagnoses")
    cols = (*FAULTS, NO_FAULT)
    out = np.zeros((len(FAULTS), len(cols)), dtype=int)
    for i, f in enumerate(FAULTS):
        rows = t == f
        for j, g in enumerate(cols):
            out[i, j] = int((rows & (d == g)).sum())
    return out


def fault_windows(truth: Labels | None) -> list[tuple[str, int, int]]:
    """(kind, first index, stop index) of each run of one injected fault, in array positions."""
    if truth is None:
        return []
    return fault_events(truth)


# -- drawing helpers ----------------------------------------------------------------------------


def _shade_windows(ax, x: np.ndarray, windows, label_top: bool = False) -> None:
    """Shade each fault window from its first to its last sample (x values)."""
    for kind, a, b in windows:
        x0 = x[a] - 0.5
        x1 = x[b - 1] + 0.5
        ax.axvspan(x0, x1, color=FAULT_COLOURS.get(kind, "#999999"), alpha=0.16, lw=0)
        if label_top:
            ax.annotate(
                FAULT_SHORT.get(kind, kind),
                xy=((x0 + x1) / 2, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(0, 2),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=8,
                color=FAULT_COLOURS.get(kind, "#555555"),
            )


def _label_windows_inside(ax, x: np.ndarray, windows) -> None:
    """Fault names just inside the top of the axes (where a top axis leaves no room above)."""
    for kind, a, b in windows:
        ax.text(
            (x[a] + x[b - 1]) / 2,
            0.97,
            FAULT_SHORT.get(kind, kind),
            transform=ax.get_xaxis_transform(),
            ha="center",
            va="top",
            fontsize=8,
            color=FAULT_COLOURS.get(kind, "#555555"),
        )


def _window_legend_handles(windows):
    from matplotlib.patches import Patch

    kinds = list(dict.fromkeys(k for k, _, _ in windows))
    return [
        Patch(
            color=FAULT_COLOURS.get(k, "#999999"),
            alpha=0.3,
            label=f"injected: {FAULT_LABELS.get(k, k)}",
        )
        for k in kinds
    ]


def _seconds_axis(ax) -> None:
    """A top axis in seconds of scenario time (sample index x 20 ms)."""
    sec = ax.secondary_xaxis(
        "top", functions=(lambda s: s * SAMPLE_TIME_S, lambda t: t / SAMPLE_TIME_S)
    )
    sec.set_xlabel(f"scenario time, s (sample x {SAMPLE_TIME_S * 1000:.0f} ms)", fontsize=8)
    sec.tick_params(labelsize=8)


def _finish_x(ax, x: np.ndarray) -> None:
    ax.set_xlim(float(x[0]) - 0.5, float(x[-1]) + 0.5)
    ax.set_xlabel("sample")
    ax.grid(True, alpha=0.3, lw=0.5)


def _bottom_legend(fig, handles, ncol: int | None = None) -> None:
    if handles:
        fig.legend(
            handles=handles,
            loc="outside lower center",
            ncol=ncol or min(len(handles), 4),
            fontsize=8,
            frameon=False,
        )


# -- figures ------------------------------------------------------------------------------------


def residuals_figure(
    sample: np.ndarray,
    residuals: np.ndarray,
    hi: Sequence[float] | None,
    lo: Sequence[float] | None,
    truth: Labels | None = None,
    *,
    filtered: bool = True,
    subtitle: str = "",
):
    """Paper Fig. 8 (filtered) or Fig. 7 (unfiltered): the three residuals with their thresholds.

    residuals: (N, 3) scaled residuals, CHANNELS order. hi/lo: positive threshold magnitudes per
    channel (an alarm above +hi or below -lo), None to draw none. truth: per-sample labels for the shaded windows.
    """
    x = np.asarray(sample, dtype=float)
    e = np.asarray(residuals, dtype=float)
    windows = fault_windows(truth)
    fig = _figure(10.0, 7.2)
    axes = fig.subplots(3, 1, sharex=True)
    which = "filtered (eq. 8)" if filtered else "unfiltered"
    title = f"Residuals, {which}: measured minus independent model, scaled to the training range"
    fig.suptitle(title + (f"\n{subtitle}" if subtitle else ""), fontsize=10)
    thr_handle = None
    thr_label = (
        "detection threshold" if filtered else "detection threshold (applies after filtering)"
    )
    for c, ax in enumerate(axes):
        _shade_windows(ax, x, windows, label_top=(c == 0))
        ax.plot(x, e[:, c], color=LINE_COLOUR, lw=0.6, label="residual")
        if hi is not None and lo is not None:
            thr_handle = ax.axhline(hi[c], color=THRESHOLD_COLOUR, ls="--", lw=1.0, label=thr_label)
            ax.axhline(-lo[c], color=THRESHOLD_COLOUR, ls="--", lw=1.0)
            # Threshold values at the right edge, where they do not hide the trace.
            ax.annotate(
                f"+{hi[c]:.4f}",
                xy=(1.0, hi[c]),
                xycoords=("axes fraction", "data"),
                xytext=(3, 0),
                textcoords="offset points",
                va="center",
                fontsize=7,
                color=THRESHOLD_COLOUR,
            )
            ax.annotate(
                f"-{lo[c]:.4f}",
                xy=(1.0, -lo[c]),
                xycoords=("axes fraction", "data"),
                xytext=(3, 0),
                textcoords="offset points",
                va="center",
                fontsize=7,
                color=THRESHOLD_COLOUR,
            )
        ch = CHANNELS[c]
        ax.set_ylabel(f"{ch}\n(scaled)", fontsize=9)
        ax.set_title(f"{chr(ord('a') + c)}) {CHANNEL_LABELS[ch]}", fontsize=9, loc="left")
        ax.grid(True, alpha=0.3, lw=0.5)
    _finish_x(axes[-1], x)
    handles = [axes[0].get_lines()[0]]
    if thr_handle is not None:
        handles.append(thr_handle)
    _bottom_legend(fig, handles + _window_legend_handles(windows))
    return fig


def combined_figure(
    sample: np.ndarray,
    combined: np.ndarray,
    threshold: float,
    truth: Labels | None = None,
    detected: np.ndarray | None = None,
    *,
    subtitle: str = "",
):
    """Paper Fig. 9: the combined residual re = sqrt(e_n^2 + e_p^2 + e_t^2) (eq. 9), its threshold
    and (optionally) a strip of the samples the detector flagged (any channel or re over its
    threshold). When re peaks far above the threshold, a second panel zooms on the threshold so
    that near-misses and false alarms stay visible."""
    x = np.asarray(sample, dtype=float)
    re = np.asarray(combined, dtype=float)
    windows = fault_windows(truth)
    peak = float(np.nanmax(re)) if len(re) else 0.0
    zoom = peak > 5.0 * threshold > 0.0
    ratios = [3.0] + ([1.6] if zoom else []) + ([0.35] if detected is not None else [])
    fig = _figure(10.0, 3.4 + 1.5 * zoom + 0.5 * (detected is not None))
    axes = fig.subplots(len(ratios), 1, sharex=True, gridspec_kw={"height_ratios": ratios})
    axes = list(np.atleast_1d(axes))
    fig.suptitle(
        "Combined residual re = sqrt(e_speed² + e_pressure² + e_temperature²) (eq. 9)"
        + (f"\n{subtitle}" if subtitle else ""),
        fontsize=10,
    )
    plots_axes = axes[: 1 + zoom]
    handles = []
    for n, ax in enumerate(plots_axes):
        _shade_windows(ax, x, windows, label_top=False)
        (line,) = ax.plot(x, re, color=LINE_COLOUR, lw=0.6, label="combined residual re")
        thr = ax.axhline(
            threshold, color=THRESHOLD_COLOUR, ls="--", lw=1.0, label=f"threshold {threshold:.4f}"
        )
        ax.set_ylim(0.0, 4.0 * threshold if n == 1 else None)
        ax.set_ylabel("re (scaled)" if n == 0 else "zoom:\n0 to 4x threshold", fontsize=9)
        ax.grid(True, alpha=0.3, lw=0.5)
        if n == 0:
            handles = [line, thr]
            _label_windows_inside(ax, x, windows)
    if detected is not None:
        ax = axes[-1]
        det = np.asarray(detected, dtype=bool)
        _shade_windows(ax, x, windows)
        # One bar per detected sample: contiguous detections merge into bands.
        ax.fill_between(x, 0, 1, where=det, step="mid", color=THRESHOLD_COLOUR, lw=0)
        ax.set_ylim(0, 1)
        ax.set_yticks([])
        ax.set_ylabel("detected", fontsize=8, rotation=0, ha="right", va="center")
    _finish_x(axes[-1], x)
    _seconds_axis(axes[0])
    if detected is not None:
        from matplotlib.patches import Patch

        handles.append(
            Patch(color=THRESHOLD_COLOUR, label="detected: any channel or re over its threshold")
        )
    _bottom_legend(fig, handles + _window_legend_handles(windows))
    return fig


def classifier_figure(
    sample: np.ndarray,
    outputs: np.ndarray | None,
    threshold: float,
    truth: Labels | None = None,
    isolated: Labels | None = None,
    confidence: np.ndarray | None = None,
    *,
    subtitle: str = "",
):
    """Paper Fig. 12: the five filtered classifier outputs with the isolation threshold.

    outputs: (N, 5) filtered outputs in FAULTS order (from re-running the model on the log), or
    None when only a trace is at hand: then each panel shows the trace's confidence on the
    samples isolated to that fault, which is that output only where it won.
    """
    x = np.asarray(sample, dtype=float)
    windows = fault_windows(truth)
    iso = None if isolated is None else np.asarray(isolated, dtype=object)
    fig = _figure(10.0, 9.0)
    axes = fig.subplots(len(FAULTS), 1, sharex=True)
    what = (
        "filtered classifier outputs (eq. 8)"
        if outputs is not None
        else "confidence of the isolated fault (the trace holds only the winning output)"
    )
    rule = f"a sample is isolated to a fault when detected and that output is the largest and >= {threshold:g}"
    if outputs is not None:
        rule += "\n(coloured bars under each panel: the samples the trace isolated to that fault)"
    fig.suptitle(
        f"Fault isolation: {what}\n{rule}" + (f"\n{subtitle}" if subtitle else ""), fontsize=10
    )
    handles = []
    for i, (f, ax) in enumerate(zip(FAULTS, axes, strict=True)):
        _shade_windows(ax, x, windows, label_top=(i == 0))
        if outputs is not None:
            (h,) = ax.plot(
                x, np.asarray(outputs)[:, i], color=LINE_COLOUR, lw=0.6, label="classifier output"
            )
        else:
            mask = iso == f if iso is not None else np.zeros(len(x), dtype=bool)
            h = ax.scatter(
                x[mask],
                np.asarray(confidence)[mask],
                s=2,
                color=LINE_COLOUR,
                label="confidence where isolated to this fault",
            )
        if i == 0:
            handles.append(h)
        t = ax.axhline(
            threshold,
            color=THRESHOLD_COLOUR,
            ls="--",
            lw=1.0,
            label=f"isolation threshold {threshold:g}",
        )
        if i == 0:
            handles.append(t)
        if iso is not None and outputs is not None:
            mask = iso == f
            if mask.any():
                r = ax.scatter(
                    x[mask],
                    np.full(int(mask.sum()), 0.0),
                    marker="|",
                    s=25,
                    color=FAULT_COLOURS[f],
                    transform=ax.get_xaxis_transform(),
                    clip_on=False,
                    label="isolated to this fault (trace)",
                    zorder=3,
                )
                if len(handles) < 3:
                    handles.append(r)
        ax.set_ylim(-0.25, 1.25)
        ax.set_yticks([0.0, 0.5, 1.0])
        ax.set_ylabel("output", fontsize=8)
        ax.set_title(f"{chr(ord('a') + i)}) {FAULT_LABELS[f]}", fontsize=9, loc="left")
        ax.grid(True, alpha=0.3, lw=0.5)
    _finish_x(axes[-1], x)
    _bottom_legend(fig, handles + _window_legend_handles(windows), ncol=4)
    return fig


def confusion_figure(counts: np.ndarray, *, subtitle: str = ""):
    """The per-sample confusion matrix: rows injected fault, columns diagnosed (incl. none).

    counts: (5, 6) from :func:`confusion_counts`. Cells are coloured by the row fraction and
    show the count and the percentage of the row.
    """
    counts = np.asarray(counts, dtype=int)
    totals = counts.sum(1, keepdims=True)
    frac = np.divide(counts, totals, out=np.zeros(counts.shape, dtype=float), where=totals > 0)
    fig = _figure(7.8, 5.4)
    ax = fig.subplots()
    im = ax.imshow(frac, cmap="Blues", vmin=0.0, vmax=1.0, aspect="auto")
    cols = [FAULT_SHORT[f] for f in FAULTS] + ["none\n(missed or\nnot isolated)"]
    rows = [f"{FAULT_LABELS[f]}\n{int(totals[i, 0])} samples" for i, f in enumerate(FAULTS)]
    ax.set_xticks(range(len(cols)), cols, fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_xlabel("diagnosed (isolated fault)")
    ax.set_ylabel("injected fault")
    for i in range(counts.shape[0]):
        for j in range(counts.shape[1]):
            v = frac[i, j]
            ax.text(
                j,
                i,
                f"{counts[i, j]}\n{100 * v:.0f}%",
                ha="center",
                va="center",
                fontsize=8,
                color="white" if v > 0.6 else "black",
            )
    ax.set_xticks(np.arange(-0.5, counts.shape[1]), minor=True)
    ax.set_yticks(np.arange(-0.5, counts.shape[0]), minor=True)
    ax.grid(which="minor", color="white", lw=1.5)
    ax.tick_params(which="minor", length=0)
    cb = fig.colorbar(im, ax=ax, shrink=0.8)
    cb.set_label("fraction of the row")
    fig.suptitle(
        "Confusion matrix, per sample, over fault-present samples"
        + (f"\n{subtitle}" if subtitle else ""),
        fontsize=10,
    )
    return fig


def save(fig, path: str | Path, colours: int = 256) -> Path:
    """Write a figure as a palette PNG (``colours`` colours: line plots need few, and the files
    stay small enough for docs); returns the path."""
    from PIL import Image  # a matplotlib dependency

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    img = Image.fromarray(np.ascontiguousarray(rgb)).quantize(
        colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE
    )
    img.save(p, format="PNG", optimize=True)
    return p
