"""Figures of the unload-reload cycles (``docs/cycles.md``).

Strains are plotted in %, stresses in MPa, damages in %. Each function draws on the axes
given (or a new figure) and returns the figure (:mod:`cemgran.figures`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..cycles import log_strain
from ..loading import BRANCH_LOADING, BRANCH_RELOADING, BRANCH_UNLOADING
from . import figure_and_axes

_BRANCH_STYLE = {BRANCH_LOADING: ("loading", "k", "-"),
                 BRANCH_UNLOADING: ("unloading", "tab:blue", "-"),
                 BRANCH_RELOADING: ("reloading", "tab:orange", "--")}


def plot_cycle_curve(strain, stress, branch, cycle, ax: Axes | None = None,
                     table: Sequence[dict] | None = None) -> Figure:
    """σ_macro against ε_macro with its unload-reload cycles.

    The loading rows are one line; each cycle's unloading and reloading rows are drawn
    from the row it started from. With ``table`` (:func:`cemgran.cycles.cycle_table`) each
    cycle also gets the line of its unloading modulus through the bottom of its unloading.

    Parameters
    ----------
    strain, stress : array_like
        The curve's rows: strain (fraction) and σ_macro (MPa, compression positive).
    branch, cycle : array_like of int
        Each row's branch code and cycle index (``curve/branch``, ``curve/cycle``).
    ax : Axes, optional
    table : sequence of dict, optional

    Returns
    -------
    Figure
    """
    strain, stress = np.asarray(strain, float), np.asarray(stress, float)
    branch, cycle = np.asarray(branch, int), np.asarray(cycle, int)
    fig, ax = figure_and_axes(ax, (6.4, 4.4))
    load = branch == BRANCH_LOADING
    label, color, style = _BRANCH_STYLE[BRANCH_LOADING]
    ax.plot(100 * strain[load], stress[load], style, color=color, label=label)
    for code in (BRANCH_UNLOADING, BRANCH_RELOADING):
        label, color, style = _BRANCH_STYLE[code]
        for i in sorted(set(cycle[cycle >= 0].tolist())):
            rows = np.nonzero((cycle == i) & (branch == code))[0]
            if len(rows) == 0:
                continue
            # from the row before (the cycle's start, or its bottom) through the branch
            rows = np.r_[rows[0] - 1, rows]
            ax.plot(100 * strain[rows], stress[rows], style, color=color, marker=".",
                    label=label if i == min(cycle[cycle >= 0]) else None)
    for r in table or ():
        m = r["M_unload_MPa"]
        down = np.nonzero((cycle == r["cycle"]) & (branch == BRANCH_UNLOADING))[0]
        eb, sb = float(strain[down[-1]]), float(stress[down[-1]])
        e = np.linspace(eb, r["strain"], 2)
        # the line of slope M_unload in log strain, drawn against ε through the bottom of
        # the branch, which it was fitted to
        ax.plot(100 * e, sb + m * (log_strain(e) - log_strain(eb)), ":", color="0.4",
                label="M_unload" if r is table[0] else None)
    ax.set_xlabel("ε_macro (%)")
    ax.set_ylabel("σ_macro (MPa)")
    ax.legend(loc="upper left")
    return fig


def plot_cycle_damage(table: Sequence[dict], ax: Axes | None = None,
                      d_ave_curve: tuple | None = None) -> Figure:
    """d_static, d_macro and d_ave against the strain of the cycles.

    Parameters
    ----------
    table : sequence of dict
        Rows of :func:`cemgran.cycles.cycle_table` (``strain``, ``d_static``, ``d_ave``,
        ``d_macro``, None where the cycle's state was not probed).
    ax : Axes, optional
    d_ave_curve : (strain, d_ave), optional
        The loading rows' d_ave (fractions), drawn as a line under the cycles' points.

    Returns
    -------
    Figure
    """
    fig, ax = figure_and_axes(ax, (6.4, 4.4))
    e = np.array([r["strain"] for r in table], float) * 100
    if d_ave_curve is not None:     # one legend entry for d_ave: the points carry it
        ax.plot(100 * np.asarray(d_ave_curve[0]), 100 * np.asarray(d_ave_curve[1]), "-",
                color="0.7")
    ax.plot(e, [100 * r["d_static"] for r in table], "o-", label="d_static = 1 − M_unload/M0")
    waves = [(x, r["d_macro"]) for x, r in zip(e, table) if r.get("d_macro") is not None]
    if waves:
        ax.plot(*zip(*[(x, 100 * d) for x, d in waves]), "s-", label="d_macro (waves, eq. 1)")
    ax.plot(e, [100 * r["d_ave"] for r in table], "^",
            label="d_ave (the bonds' average; grey: the loading)")
    ax.axhline(0, color="0.8", lw=0.8)
    ax.set_xlabel("ε_macro (%)")
    ax.set_ylabel("damage (%)")
    ax.legend(loc="upper left")
    return fig


__all__ = ["plot_cycle_curve", "plot_cycle_damage"]
