"""Figures of the shear-wave probing: Vp/Vs and the shear macroscopic damage against strain.

Both read the ``shear`` rows of ``analysis.json`` (:func:`cemgran.measure.shear_table`):
one curve per probing direction and frequency. Each draws on the axes given (``ax=``) or
a new figure and returns the figure; strains are shown in per cent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from . import figure_and_axes, save_figure

# The bound Vp/Vs > √2 of an isotropic solid with λ > 0 (a positive Poisson's ratio).
SQRT2 = math.sqrt(2.0)
_MARKERS = {"y": "o", "x": "s"}
_STYLES = ("-", "--", ":", "-.")


def _series(rows: Sequence[dict], key: str) -> dict[tuple[str, float], tuple[list, list]]:
    """(direction, frequency) → (strain %, values) of the rows where ``key`` is set, in
    strain order."""
    out: dict[tuple[str, float], tuple[list, list]] = {}
    for r in sorted(rows, key=lambda r: r["strain"]):
        if r.get(key) is None:
            continue
        xs, ys = out.setdefault((r["direction"], float(r["frequency_MHz"])), ([], []))
        xs.append(100 * r["strain"])
        ys.append(r[key])
    return dict(sorted(out.items()))


def _check_rows(rows: Sequence[dict]) -> None:
    if not rows:
        raise ValueError("rows: expected the shear rows of analysis.json (probe.polarisations "
                         "with \"S\"), got none")


def _plot_series(ax: Axes, rows: Sequence[dict], key: str, label: str, scale: float = 1.0,
                 **style) -> None:
    """One line per (direction, frequency) of ``key`` against strain: the frequency sets the
    line style, the direction the marker; ``label`` is formatted with ``d`` and ``f``."""
    freqs = sorted({float(r["frequency_MHz"]) for r in rows})
    for (d, f), (x, y) in _series(rows, key).items():
        ax.plot(x, [scale * v for v in y], _STYLES[freqs.index(f) % len(_STYLES)],
                marker=_MARKERS.get(d, "^"), label=label.format(d=d, f=f), **style)


def plot_vp_over_vs(rows: Sequence[dict], ax: Axes | None = None) -> Figure:
    """Vp/Vs against strain, one curve per direction and frequency, with the √2 bound.

    Parameters
    ----------
    rows : list of dict
        ``analysis.json``'s ``shear`` rows (``strain``, ``direction``, ``frequency_MHz``,
        ``Vp_over_Vs``).
    ax : Axes, optional
        Where to draw; default a new figure.
    """
    _check_rows(rows)
    fig, ax = figure_and_axes(ax, (5.5, 3.8))
    _plot_series(ax, rows, "Vp_over_Vs", "along {d}, {f:g} MHz")
    ax.axhline(SQRT2, color="0.5", lw=0.8, ls=":", label="√2 (ν = 0)")
    ax.set_xlabel("strain ε (%)")
    ax.set_ylabel("Vp / Vs")
    ax.set_title("Vp/Vs (time of flight, P and S pulses)", fontsize=9)
    ax.legend(fontsize=7)
    return fig


def plot_shear_damage(rows: Sequence[dict], ax: Axes | None = None) -> Figure:
    """d_macro,S = 1 − μ/μ0 against strain beside d_macro (eq. 1, P) and d_ave.

    Parameters
    ----------
    rows : list of dict
        ``analysis.json``'s ``shear`` rows (``d_macro_S``, ``d_macro``, ``d_ave``).
    ax : Axes, optional
        Where to draw; default a new figure.
    """
    _check_rows(rows)
    fig, ax = figure_and_axes(ax, (5.5, 3.8))
    _plot_series(ax, rows, "d_macro_S", "d_macro,S along {d}, {f:g} MHz", 100,
                 color="tab:red")
    _plot_series(ax, rows, "d_macro", "d_macro (P) along {d}, {f:g} MHz", 100,
                 color="tab:blue", mfc="none")
    first = _series(rows, "d_ave")
    if first:
        x, y = next(iter(first.values()))
        ax.plot(x, [100 * v for v in y], color="black", lw=1.2, label="d_ave")
    ax.set_xlabel("strain ε (%)")
    ax.set_ylabel("damage (%)")
    ax.set_title("shear damage 1 − μ/μ0 against the P-wave and average damage", fontsize=9)
    ax.legend(fontsize=7)
    return fig


def shear_figures(cfg, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Report maker (:mod:`cemgran.figures.report_figures` signature): Vp/Vs and the shear
    damage of a run's S probes, or nothing when it has none."""
    rows = analysis.get("shear") or []
    if not rows:
        return []
    out = []
    if any(r.get("Vp_over_Vs") is not None for r in rows):
        out.append(save_figure(plot_vp_over_vs(rows), Path(rdir) / "shear_vp_over_vs.png"))
    if any(r.get("d_macro_S") is not None for r in rows):
        out.append(save_figure(plot_shear_damage(rows), Path(rdir) / "shear_damage.png"))
    return out
