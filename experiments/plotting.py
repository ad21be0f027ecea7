"""The experiments' one plotting helper: a figure of panels saved as PNG (matplotlib, Agg backend).

    with figure(out / "step.png", 2, sharex=True, title="…") as ax:
        ax[0].plot(t, y, label="gpc")
        style(ax[0], ylabel="ω [rad/s]", legend=True)

On leaving the block the figure is laid out, written at ``DPI`` and closed, also when the block
raises (no figure left open across experiments).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

DPI = 110


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed), imported only when plotting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def figure(path: Path, nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] = (8.0, 4.5),
           sharex: bool = False, title: str | None = None, suptitle: str | None = None) -> Iterator:
    """A figure of ``nrows × ncols`` panels (a flat sequence of axes); ``title`` goes on the first
    panel, ``suptitle`` above them all."""
    plt = pyplot()
    fig, axes = plt.subplots(nrows, ncols, figsize=figsize, sharex=sharex, squeeze=False)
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
          legend: bool = False, grid: bool = False, **legend_kw) -> None:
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
        ax.legend(**legend_kw)
