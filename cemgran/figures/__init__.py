"""Figures of the paper, one module per stage.

Every figure function draws on the axes (``ax=``, or ``axes=`` for a figure of several
panels) or the figure (``fig=``) it is given, or on a new
:class:`matplotlib.figure.Figure`, and returns the figure. No module here picks a
matplotlib backend or imports pyplot: a notebook shows the returned figure inline with its
own backend, and :meth:`Figure.savefig` writes it without any (:func:`save_figure`). Only
the report stage (:mod:`cemgran.report`) writes figure files.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def new_figure(figsize: tuple[float, float]) -> Figure:
    """A figure of ``figsize`` (inches) with the constrained layout, outside pyplot."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def figure_and_axes(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes]:
    """``ax`` and its figure, or a new figure of ``figsize`` (inches) with one axes."""
    if ax is not None:
        return ax.figure.figure, ax          # the root figure, also of an axes in a subfigure
    fig = new_figure(figsize)
    return fig, fig.add_subplot()


def figure_and_panels(axes: Sequence[Axes] | None, figsize: tuple[float, float], rows: int,
                      cols: int) -> tuple[Figure, list[Axes]]:
    """``axes`` (``rows × cols`` of them) and their figure, or a new figure of ``figsize``
    (inches) with a ``rows × cols`` grid of panels, listed row by row."""
    if axes is None:
        fig = new_figure(figsize)
        return fig, list(fig.subplots(rows, cols, squeeze=False).flat)
    axes = list(axes)
    if len(axes) != rows * cols:
        raise ValueError(f"axes: expected {rows * cols} Axes, got {len(axes)}")
    return axes[0].figure.figure, axes


def save_figure(fig: Figure, out: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` as the PNG ``out`` and a PDF beside it; return the PNG's path.

    A figure made through pyplot (by code outside this package) is closed after, so that
    pyplot does not keep it; pyplot is not imported for that.
    """
    out = Path(out).with_suffix(".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    fig.savefig(out.with_suffix(".pdf"))
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close(fig)
    return out
