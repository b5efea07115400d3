"""Figures of the quasi-static loading (Figures 4, 5, 6 and 15 of the paper) from loading.h5.

Strains are plotted in %, stresses in MPa, positions in mm. Each function draws on the axes
or figure given (or a new figure) and returns the figure (:mod:`cemgran.figures`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.layout_engine import ConstrainedLayoutEngine
from matplotlib.tri import Triangulation

from ..store import macro_stress
from . import figure_and_panels

PAPER_M0_GPA = 12.6


def _state(f: h5py.File, name: str | None) -> h5py.Group:
    states = f["states"]
    if name is None:  # the last stored state
        name = max(states, key=lambda n: states[n].attrs["strain"])
    if name not in states:
        raise KeyError(f"state {name!r} not in loading.h5; stored: {sorted(states)}")
    return states[name]


def fig4_stress_strain(h5: str | Path, axes: Sequence[Axes] | None = None) -> Figure:
    """Figure 4: σ_macro and d_ave against ε_macro, the linear fit M0 ε and the stored states.

    (a) the whole curve, (b) a zoom on the low strains with the strains of the first plastic
    and the first damaged bond, each its own line style and legend entry (they are often a
    few hundredths of a percent apart, too close for labels on the plot).

    Parameters
    ----------
    h5 : path-like
        A ``loading.h5`` (:func:`cemgran.loading.loading_stage`).
    axes : pair of Axes, optional
        Where panels (a) and (b) go (a d_ave axis is added to each); default a new figure.

    Returns
    -------
    Figure
    """
    with h5py.File(h5, "r") as f:
        c = f["curve"]
        e, s, d = c["strain"][:] * 100, macro_stress(f), c["d_ave"][:] * 100
        m0 = float(f.attrs["M0_GPa"])
        e_pl = float(f.attrs["strain_first_plastic"]) * 100
        e_dm = float(f.attrs["strain_first_damage"]) * 100
        states = sorted(float(g.attrs["strain"]) * 100 for g in f["states"].values())
    fig, axes = figure_and_panels(axes, (11, 4.8), 1, 2)
    onsets = [(val, lab, style) for val, lab, style in
              ((e_pl, "first plastic bond", ("tab:orange", "--")),
               (e_dm, "first damaged bond", ("tab:purple", ":"))) if np.isfinite(val)]
    handles = {}
    for ax, zoom in zip(axes, (False, True)):
        emax = e.max() if not zoom else min(e.max(), 3 * max(e_dm if e_dm == e_dm else 0, 0.2))
        sel = e <= emax + 1e-12
        (handles["σ_macro"],) = ax.plot(e[sel], s[sel], "k.-", ms=3, lw=1, label="σ_macro")
        # the fit line stops a little above the largest stress, so the curve keeps the axes
        e_fit = min(emax, 1.25 * s[sel].max() / (m0 * 1e3 / 100)) if m0 > 0 else emax
        ef = np.linspace(0, e_fit, 50)
        (handles["fit"],) = ax.plot(ef, m0 * 1e3 * ef / 100, "r-", lw=1,
                                    label=f"linear fit M0 = {m0:.2f} GPa "
                                          f"(paper {PAPER_M0_GPA})")
        for st in states:
            if st <= emax:
                handles["states"] = ax.axvline(st, color="tab:green", lw=0.7, alpha=0.7,
                                               label="stored states")
        if zoom:
            for val, lab, (colour, ls) in onsets:
                handles[lab] = ax.axvline(val, color=colour, ls=ls, lw=1.2,
                                          label=f"{lab}: ε_macro = {val:.3f} %")
        ax.set_xlabel("ε_macro (%)")
        ax.set_ylabel("σ_macro (MPa)")
        ax2 = ax.twinx()
        (handles["d_ave"],) = ax2.plot(e[sel], d[sel], color="tab:blue", lw=1.2,
                                       label="d_ave (right axis)")
        ax2.set_ylabel("d_ave (%)", color="tab:blue")
        ax.set_title("(b) low strains" if zoom else "(a) loading curve")
    order = ["σ_macro", "fit", "d_ave", "states"] + [lab for _, lab, _ in onsets]
    shown = [handles[k] for k in order if k in handles]
    if isinstance(fig.get_layout_engine(), ConstrainedLayoutEngine):
        # one legend for both panels, below them: the curves fill the panels' corners
        fig.legend(handles=shown, loc="outside lower center", ncol=3, fontsize=8,
                   frameon=False)
    else:
        axes[1].legend(handles=shown, loc="best", fontsize=7)
    return fig


def _triangulation(g: h5py.Group) -> Triangulation:
    v = g["vertices"][:]
    return Triangulation(v[:, 0], v[:, 1], g["triangles"][:])


def fig5_stress_maps(h5: str | Path, state: str | None = None,
                     axes: Sequence[Axes] | None = None) -> Figure:
    """Figure 5: von Mises equivalent stress (top) and mean stress (bottom) maps, MPa.

    Parameters
    ----------
    h5 : path-like
        A ``loading.h5``.
    state : str, optional
        A stored state's name (e.g. ``"e0.0120"``); default the last stored.
    axes : pair of Axes, optional
        Where the two maps go; default a new figure.
    """
    from ..vtu import von_mises

    with h5py.File(h5, "r") as f:
        g = _state(f, state)
        tri = _triangulation(g)
        s = g["stress"][:].mean(axis=1)
        name, strain = g.name.split("/")[-1], float(g.attrs["strain"])
    vm = von_mises(s)
    mean = (s[:, 0] + s[:, 1] + s[:, 3]) / 3
    fig, axes = figure_and_panels(axes, (10, 7.2), 2, 1)
    for ax, val, lab, cmap in ((axes[0], vm, "von Mises σ_eq (MPa)", "inferno"),
                               (axes[1], mean, "mean stress tr σ / 3 (MPa)", "coolwarm")):
        if cmap == "coolwarm":
            lim = np.percentile(np.abs(val), 99.5)
            pc = ax.tripcolor(tri, facecolors=val, cmap=cmap, vmin=-lim, vmax=lim)
        else:
            pc = ax.tripcolor(tri, facecolors=val, cmap=cmap, vmax=np.percentile(val, 99.5))
        fig.colorbar(pc, ax=ax, label=lab, shrink=0.9)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    axes[0].set_title(f"state {name}: ε_macro = {100 * strain:.2f} %")
    return fig


def fig6_damage_map(h5: str | Path, state: str | None = None, n_zoom: int = 4,
                    bond_tag0: int = 100001, fig: Figure | None = None) -> Figure:
    """Figure 6: damage map (top) and zooms on the most damaged bonds coloured by εᵖ, each
    titled with its ∫d and, where the state has it, its meshed area over its packed area
    (below 100 % where the bond is crushed).

    Parameters
    ----------
    h5 : path-like
        A ``loading.h5``.
    state : str, optional
        A stored state's name; default the last stored.
    n_zoom : int
        How many of the most damaged bonds get a zoom (they share the bottom row).
    bond_tag0 : int
        Region tag of bond 0 in the mesh (bond ``j`` is ``bond_tag0 + j``).
    fig : Figure, optional
        An empty figure to draw into (its panels are placed by hand); default a new one.
    """
    if n_zoom < 0:
        raise ValueError(f"n_zoom = {n_zoom!r} is invalid; allowed: >= 0")
    with h5py.File(h5, "r") as f:
        g = _state(f, state)
        tri = _triangulation(g)
        d = g["damage"][:].mean(axis=1)
        ep = g["eps_p"][:].mean(axis=1)
        region = g["region"][:]
        v = g["vertices"][:]
        t = g["triangles"][:]
        bond_d = g["bond_damage"][:]
        area_ratio = g["bond_area_ratio"][:] if "bond_area_ratio" in g else None
        name, strain = g.name.split("/")[-1], float(g.attrs["strain"])
    if fig is None:
        fig = Figure(figsize=(11, 7.5))
    ax = fig.add_axes([0.06, 0.45, 0.86, 0.5])
    pc = ax.tripcolor(tri, facecolors=d, cmap="magma_r", vmin=0, vmax=max(d.max(), 1e-6))
    fig.colorbar(pc, ax=ax, label="damage d", shrink=0.8)
    ax.set_aspect("equal")
    ax.set_title(f"damage, state {name} (ε_macro = {100 * strain:.2f} %)")
    order = np.argsort(bond_d)[::-1][:n_zoom]
    centroid = v[t].mean(axis=1)
    for i, j in enumerate(order):
        sel = region == bond_tag0 + j
        if not sel.any():
            continue
        c = centroid[sel]
        lo, hi = c.min(axis=0), c.max(axis=0)
        pad = 0.3 * max(hi - lo) + 0.02
        box = (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)
        ax.plot([box[0], box[1], box[1], box[0], box[0]], [box[2], box[2], box[3], box[3], box[2]],
                color="tab:cyan", lw=0.8)
        ax.text(box[1], box[3], str(i + 1), color="tab:cyan", fontsize=8)
        width = 0.94 / max(n_zoom, 4)
        zx = fig.add_axes([0.06 + i * width, 0.05, 0.85 * width, 0.32])
        zc = zx.tripcolor(tri, facecolors=ep, cmap="viridis", vmin=0,
                          vmax=max(ep[sel].max(), 1e-9))
        zx.set_xlim(box[0], box[1])
        zx.set_ylim(box[2], box[3])
        zx.set_aspect("equal")
        title = f"{i + 1}: bond {j}, ∫d = {bond_d[j]:.2e} mm²"
        if area_ratio is not None:
            title += f", area {100 * area_ratio[j]:.0f} %"   # of its packed area: crushing
        zx.set_title(title, fontsize=7)
        zx.tick_params(labelsize=6)
        fig.colorbar(zc, ax=zx, label="εᵖ", shrink=0.8)
    return fig


def fig15_damage_anisotropy(angles: np.ndarray, states: Sequence[tuple[float, np.ndarray]],
                            strain_curve: np.ndarray, area_curve: np.ndarray,
                            axis: str = "y", axes: Sequence[Axes] | None = None) -> Figure:
    """Figure 15 (c, d): damage against bond angle per state, and the x- and y-bond damage.

    The maps of panels (a, b) are Figures 5 and 6 of the same state.

    Parameters
    ----------
    angles : array of float
        Each bond's axis angle, radians (``bonds/angle`` of ``packing.h5``).
    states : sequence of (strain, bond integrals)
        Per loaded state, ε_macro (fraction) and ∫ d over each bond (mm²), by strain.
    strain_curve, area_curve : array of float
        The loading curve's ε_macro and sample area (mm²): each state's d_ave of a class is
        its bonds' ∫ d over the area at that strain.
    axis : {"x", "y"}
        The loading's compression axis, for panel (d)'s title.
    axes : pair of Axes, optional
        Where panels (c) and (d) go; default a new figure.
    """
    from .. import damage

    if not states:
        raise ValueError("states: expected at least one loaded state, got none")
    fig, (c, d) = figure_and_panels(axes, (10, 3.8), 1, 2)
    for strain, integral in states:
        h = damage.damage_angle_histogram(angles, integral, bins=18)
        c.plot(np.degrees(h["centres"]), h["sum"], "o-", ms=3, label=f"{100 * strain:.2f} %")
    c.set_xlabel("bond angle θ (deg, mod 180; x-bonds at 0)")
    c.set_ylabel(r"$\int d$ over the bonds of the bin (mm²)")
    c.set_title("(c) damage against bond orientation", fontsize=10)
    c.legend(fontsize=7, title=r"$\varepsilon_{macro}$", title_fontsize=7)
    xs, dx, dy = [], [], []
    for strain, integral in states:
        area = float(np.interp(strain, strain_curve, area_curve))
        x, y = damage.class_damage(integral, angles, area)
        xs.append(100 * strain)
        dx.append(100 * x)
        dy.append(100 * y)
    d.plot(xs, dx, "o-", color="tab:red", label="x-bonds [−π/6, π/6]")
    d.plot(xs, dy, "s-", color="tab:blue", label="y-bonds [π/3, 2π/3]")
    d.set_xlabel(r"$\varepsilon_{macro}$ (%)")
    d.set_ylabel(r"$d_{ave}$ of the class (%)")
    d.set_title(f"(d) compression along {axis}", fontsize=10)
    d.legend(fontsize=8)
    for ax in (c, d):
        ax.grid(alpha=0.3)
    return fig
