"""The one plotting helper (experiments and ``hpr report``): a figure of panels saved as PNG
(matplotlib, Agg backend), and the few marks every result figure uses.

    with figure(out / "step.png", 2, sharex=True, title="…") as ax:
        reference(ax[0], t, r)                       # drawn beneath the measured lines
        ax[0].plot(t, y, label="gpc")
        style(ax[0], ylabel="ω [rad/s]", legend=True)

On leaving the block the figure is laid out, written at ``DPI`` and closed, also when the block
raises (no figure left open across experiments). ``experiments.plotting`` is this module.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

DPI = 130
REFERENCE_Z = 1.0  # the reference sits beneath every measured or estimated line (zorder 2 by default)
REFERENCE_STYLE = {"color": "tab:red", "lw": 2.6, "alpha": 0.45}


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed), imported only when plotting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def figure(path: Path, nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] = (8.0, 4.5),
           sharex: bool = False, title: str | None = None, suptitle: str | None = None,
           height_ratios: Sequence[float] | None = None, width_ratios: Sequence[float] | None = None) -> Iterator:
    """A figure of ``nrows × ncols`` panels (a flat sequence of axes); ``title`` goes on the first
    panel, ``suptitle`` above them all; ``height_ratios``/``width_ratios`` size the rows/columns."""
    plt = pyplot()
    kw = {}
    if height_ratios is not None:
        kw["height_ratios"] = list(height_ratios)
    if width_ratios is not None:
        kw["width_ratios"] = list(width_ratios)
    fig, axes = plt.subplots(nrows, ncols, figsize=figsize, sharex=sharex, squeeze=False,
                             gridspec_kw=kw or None)
    try:
        ax = axes.ravel()
        yield ax
        if title:
            ax[0].set_title(title)
        if suptitle:
            fig.suptitle(suptitle)
        fig.tight_layout()
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)


def style(ax, *, xlabel: str | None = None, ylabel: str | None = None, title: str | None = None,
          legend: bool = False, grid: bool = True, **legend_kw) -> None:
    """Labels, title, legend and grid of one panel."""
    if xlabel:
        ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if grid:
        ax.grid(True, alpha=0.3)
    if legend:
        legend_kw.setdefault("fontsize", 8)
        ax.legend(**legend_kw)


def reference(ax, x, y, label: str | None = "reference", **kw):
    """The reference as a wide grey line beneath the measured lines (zorder ``REFERENCE_Z`` unless given)."""
    return ax.plot(x, y, label=label, **{"zorder": REFERENCE_Z, **REFERENCE_STYLE, **kw})[0]


def shade_spans(ax, spans: Iterable[tuple[float, float]], label: str, color: str = "tab:red", alpha: float = 0.12):
    """Shade [start, end] intervals on the x axis (e.g. GPS outages); one legend entry."""
    for k, (a, b) in enumerate(spans):
        ax.axvspan(a, b, color=color, alpha=alpha, lw=0, label=label if k == 0 else None)


def mark_events(ax, events: Iterable[tuple[float, str]], color: str = "k", label: str | None = None) -> None:
    """A dashed vertical line at each (t, text) event; ``label`` (default the first text) in the legend."""
    for k, (t, text) in enumerate(events):
        ax.axvline(t, color=color, ls="--", lw=1.0, label=(label or text) if k == 0 else None)


def spans_where(t, mask) -> list[tuple[float, float]]:
    """The [t_start, t_end] intervals over which ``mask`` holds (samples at times ``t``)."""
    spans: list[tuple[float, float]] = []
    start = None
    for ti, m in zip(t, mask, strict=True):
        if m and start is None:
            start = float(ti)
        elif not m and start is not None:
            spans.append((start, float(ti)))
            start = None
    if start is not None:
        spans.append((start, float(t[-1])))
    return spans


def zoom_inset(ax, x0: float, x1: float, draw, bounds: Sequence[float] = (0.58, 0.08, 0.4, 0.45)):
    """An inset magnifying x ∈ [x0, x1] of ``ax``: ``draw(inset)`` plots into it (the same calls
    as the panel); the zoomed region is outlined on the panel."""
    ins = ax.inset_axes(list(bounds))
    draw(ins)
    ins.set_xlim(x0, x1)
    ys = [line.get_ydata() for line in ins.get_lines()]
    xs = [line.get_xdata() for line in ins.get_lines()]
    import numpy as np

    lo, hi = np.inf, -np.inf
    for x, y in zip(xs, ys, strict=True):
        x, y = np.asarray(x, float), np.asarray(y, float)
        sel = (x >= x0) & (x <= x1) & np.isfinite(y)
        if sel.any():
            lo, hi = min(lo, float(y[sel].min())), max(hi, float(y[sel].max()))
    if np.isfinite(lo):
        pad = 0.08 * (hi - lo or 1.0)
        ins.set_ylim(lo - pad, hi + pad)
    ins.tick_params(labelsize=7)
    ins.grid(True, alpha=0.3)
    ax.indicate_inset_zoom(ins, edgecolor="0.3")
    return ins
