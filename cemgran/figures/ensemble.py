"""Figures of an ensemble: the members' mean and 95 % band against the strain.

Every function takes bands as :func:`cemgran.ensemble.band` makes them (lists ``strain``,
``mean``, ``lo``, ``hi``, ``n``), one per case (a combination of swept values) keyed by its
label, and optionally each case's member curves (``(strain, value)`` pairs, drawn thin). It
draws on the ``ax`` given or on a new :class:`matplotlib.figure.Figure` (a main panel and,
below it, ``n``: how many members reached each strain), and returns the figure. No backend
is chosen and pyplot is not used: a notebook shows the figure, :meth:`Figure.savefig`
writes it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

Band = Mapping[str, Sequence[Any]]
Curves = Sequence[tuple[Sequence[float], Sequence[float]]]


def _new_figure(ncols: int = 1):
    """A figure of ``ncols`` columns, each a main panel over a narrow ``n`` panel."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4 * ncols if ncols > 1 else 6.4, 5.0), layout="constrained")
    grid = fig.add_gridspec(2, ncols, height_ratios=(3, 1))
    pairs = []
    for j in range(ncols):
        ax = fig.add_subplot(grid[0, j])
        nax = fig.add_subplot(grid[1, j], sharex=ax)
        pairs.append((ax, nax))
    return fig, pairs


def _nan(values: Sequence[Any]) -> list[float]:
    return [float("nan") if v is None else float(v) for v in values]


def plot_band(ax, band: Band, label: str | None = None, color: str | None = None,
              members: Curves = (), x_scale: float = 100.0, y_scale: float = 1.0,
              n_ax=None) -> None:
    """One case on ``ax``: its members thin, their mean thick, the 95 % band shaded.

    Parameters
    ----------
    ax : matplotlib Axes
    band : mapping
        ``strain`` (fraction), ``mean``, ``lo``, ``hi``, ``n`` (:func:`cemgran.ensemble.band`).
    label : str, optional
        The case; the legend adds the largest ``n``.
    color : str, optional
    members : sequence of (strain, value)
        The members' own curves.
    x_scale, y_scale : float
        Display factors (100: a fraction shown in %).
    n_ax : matplotlib Axes, optional
        Where ``n`` against the strain goes (a step line).
    """
    x = [x_scale * s for s in band["strain"]]
    for xs, ys in members:
        ax.plot([x_scale * s for s in xs], [y_scale * v for v in _nan(ys)], color=color,
                lw=0.5, alpha=0.35)
    lo = [y_scale * v for v in _nan(band["lo"])]
    hi = [y_scale * v for v in _nan(band["hi"])]
    ax.fill_between(x, lo, hi, color=color, alpha=0.25, lw=0)
    n_max = max(band["n"], default=0)
    text = f"n = {n_max}" if min(band["n"], default=0) == n_max else \
        f"n = {min(band['n'])} to {n_max}"
    ax.plot(x, [y_scale * v for v in _nan(band["mean"])], color=color, lw=2,
            marker="o" if len(x) < 20 else None, ms=3,
            label=f"{label} ({text})" if label else text)
    if n_ax is not None:
        # a dense curve (the loading's) as steps; a few states as points
        if len(x) >= 20:
            n_ax.step(x, band["n"], where="mid", color=color)
        else:
            n_ax.plot(x, band["n"], color=color, marker="o", ms=3)


def band_figure(bands: Mapping[str, Band], ylabel: str, members: Mapping[str, Curves] | None
                = None, y_scale: float = 1.0, title: str | None = None, ax=None):
    """Every case's band against ε_macro (%); returns the figure.

    Parameters
    ----------
    bands : mapping
        Case label → its band.
    ylabel : str
        The quantity and its unit as displayed.
    members : mapping, optional
        Case label → its members' curves.
    y_scale : float
        Display factor of the values (100 for a fraction in %).
    title : str, optional
    ax : matplotlib Axes, optional
        Draw there (no ``n`` panel: the legend gives the range of ``n``); default a new
        figure with the ``n`` panel below.
    """
    if ax is None:
        fig, [(ax, nax)] = _new_figure()
    else:
        fig, nax = ax.figure, None
    _draw(ax, nax, bands, members or {}, y_scale)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    return fig


def _draw(ax, nax, bands: Mapping[str, Band], members: Mapping[str, Curves],
          y_scale: float) -> None:
    for i, (case, b) in enumerate(bands.items()):
        plot_band(ax, b, label=None if case == "all" and len(bands) == 1 else case,
                  color=f"C{i}", members=members.get(case, ()), y_scale=y_scale, n_ax=nax)
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    if nax is not None:
        nax.set_ylabel("n")
        nax.set_xlabel("ε_macro (%)")
        nax.set_ylim(bottom=0)
        from matplotlib.ticker import MaxNLocator

        nax.yaxis.set_major_locator(MaxNLocator(integer=True))
        nax.grid(alpha=0.3)
        ax.tick_params(labelbottom=False)
    else:
        ax.set_xlabel("ε_macro (%)")


def stress_strain(bands: Mapping[str, Band], members: Mapping[str, Curves] | None = None,
                  ax=None):
    """σ_macro (MPa) against ε_macro (%): the paper's Figure 4 over the members."""
    return band_figure(bands, "σ_macro (MPa)", members, title="Loading curve", ax=ax)


def d_ave_strain(bands: Mapping[str, Band], members: Mapping[str, Curves] | None = None,
                 ax=None):
    """d_ave (%) against ε_macro (%): the average bond damage over the members."""
    return band_figure(bands, "d_ave (%)", members, y_scale=100.0,
                       title="Average bond damage", ax=ax)


def d_macro_strain(bands: Mapping[str, Band], members: Mapping[str, Curves] | None = None,
                   frequency_MHz: float | None = None, direction: str | None = None,
                   ax=None):
    """d_macro (%) against ε_macro (%), from the time of flight (paper Figure 13)."""
    where = f" ({frequency_MHz:g} MHz along {direction})" if frequency_MHz else ""
    return band_figure(bands, "d_macro (%)", members, y_scale=100.0,
                       title="Damage from the velocity" + where, ax=ax)


def anisotropy(bands: Mapping[str, Band], members: Mapping[str, Curves] | None = None,
               frequency_MHz: float | None = None, direction: str | None = None, ax=None):
    """Vx / Vy against ε_macro (%): the anisotropy of the velocity (paper §4)."""
    where = f" ({frequency_MHz:g} MHz)" if frequency_MHz else ""
    return band_figure(bands, "Vx / Vy", members, title="Anisotropy of the velocity" + where,
                       ax=ax)


def dvv_strain(bands: Mapping[tuple[float, str], Mapping[str, Band]],
               members: Mapping[tuple[float, str], Mapping[str, Curves]] | None = None,
               fig=None):
    """dV/V (%) against ε_macro (%), one column per probed frequency and direction.

    Parameters
    ----------
    bands : mapping
        ``(frequency MHz, direction)`` → case label → band.
    members : mapping, optional
        The same keys → case label → the members' curves.
    fig : matplotlib Figure, optional
        Draw into it (its panels are added); default a new one.
    """
    keys = list(bands)
    if fig is None:
        fig, pairs = _new_figure(len(keys))
    else:
        grid = fig.add_gridspec(2, len(keys), height_ratios=(3, 1))
        pairs = [(fig.add_subplot(grid[0, j]), None) for j in range(len(keys))]
        pairs = [(ax, fig.add_subplot(grid[1, j], sharex=ax)) for j, (ax, _) in
                 enumerate(pairs)]
    for (ax, nax), key in zip(pairs, keys):
        _draw(ax, nax, bands[key], (members or {}).get(key, {}), 100.0)
        ax.set_ylabel("dV/V (%)")
        ax.set_title(f"dV/V, {key[0]:g} MHz along {key[1]}")
    return fig
