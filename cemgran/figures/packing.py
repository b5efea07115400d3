"""Figures of the packing (Figure 2 of the paper) and of the meshes (Figures 3 and 8).

Each function draws on the axes or figure given (or a new figure) and returns the figure
(:mod:`cemgran.figures`); positions in mm, bond lengths in µm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.ticker import MaxNLocator

from . import figure_and_axes, new_figure

WALL_COLOURS = {1: "tab:blue", 2: "tab:green", 3: "tab:purple", 4: "tab:orange",
                5: "tab:red", 6: "0.3"}
WALL_NAMES = {1: "bottom wall", 2: "right wall", 3: "top wall", 4: "left wall",
              5: "bead/bond interface", 6: "free surface"}


def _draw_packing(ax, pk) -> None:
    """Beads (cut by the walls) and bonds as polygons, in mm."""
    polys = []
    t = np.linspace(0, 2 * np.pi, 90)
    for (x, y), r in zip(pk.center, pk.radius):
        pts = np.column_stack([x + r * np.cos(t), y + r * np.sin(t)])
        pts[:, 0] = np.clip(pts[:, 0], 0, pk.width)
        pts[:, 1] = np.clip(pts[:, 1], 0, pk.height)
        polys.append(Polygon(pts, closed=True))
    ax.add_collection(PatchCollection(polys, facecolor="0.8", edgecolor="0.4", lw=0.3))
    bonds = [Polygon(p) for p in pk.outlines()]
    ax.add_collection(PatchCollection(bonds, facecolor="tab:red", edgecolor="none"))
    ax.plot([0, pk.width, pk.width, 0, 0], [0, 0, pk.height, pk.height, 0], "k-", lw=0.8)
    ax.set_xlim(-0.1, pk.width + 0.1)
    ax.set_ylim(-0.1, pk.height + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")


def plot_packing_stats(pk, stats: dict | None = None, fig: Figure | None = None) -> Figure:
    """Figure 2: (a) bond length vs angle (polar), (b) polar density of the bond
    angles counted at θ and θ + π, (c) density of the bond lengths, plus the packing.

    Parameters
    ----------
    pk : Packing
    stats : dict, optional
        :func:`cemgran.packing.fabric_statistics` of ``pk`` (computed when omitted).
    fig : Figure, optional
        An empty figure to draw into; default a new one.
    """
    from ..packing import fabric_statistics

    st = stats if stats is not None else fabric_statistics(pk)
    if fig is None:
        fig = new_figure((12, 7.5))
    gs = fig.add_gridspec(2, 3, height_ratios=[1, 1.1])
    ax_a = fig.add_subplot(gs[0, 0], projection="polar")
    th, ln = st["angle"], st["length"]
    ax_a.scatter(np.concatenate([th, th + np.pi]), 1e3 * np.concatenate([ln, ln]), s=3,
                 c="tab:red", alpha=0.6)
    # few radial labels, small, in the lower-right sector: the default 22.5° ray ran them
    # into one another and into the 45° label
    ax_a.yaxis.set_major_locator(MaxNLocator(4))
    ax_a.set_rlabel_position(-67.5)
    ax_a.tick_params(axis="y", labelsize=7)
    ax_a.set_title("(a) bond length (µm) vs angle", fontsize=10, pad=12)
    ax_b = fig.add_subplot(gs[0, 1], projection="polar")
    pe, pd = st["polar_edges"], st["polar_density"]
    ax_b.bar(0.5 * (pe[1:] + pe[:-1]), pd, width=np.diff(pe), color="tab:blue",
             edgecolor="k", lw=0.3)
    ax_b.axhline(1 / (2 * np.pi), color="k", ls="--", lw=0.8)
    ax_b.set_yticklabels([])
    ax_b.set_thetamin(0)
    ax_b.set_thetamax(180)
    ax_b.set_title(f"(b) angle density (1/rad), anisotropy {st['fabric_anisotropy']:.3f}",
                   fontsize=10)
    ax_c = fig.add_subplot(gs[0, 2])
    le, ld = st["length_edges"], st["length_density"]
    ax_c.bar(1e3 * 0.5 * (le[1:] + le[:-1]), ld * np.diff(le), width=1e3 * np.diff(le),
             color="tab:green", edgecolor="k", lw=0.3)
    ax_c.set_xlabel("bond length (µm)")
    ax_c.set_ylabel("probability")
    ax_c.set_title(f"(c) lengths: {st['bonds_length_below_0.05mm']} of {st['n_bonds']} "
                   "< 50 µm", fontsize=10)
    ax_d = fig.add_subplot(gs[1, :])
    _draw_packing(ax_d, pk)
    w = st["beads_on_wall"]
    ax_d.set_title(f"{st['n_beads']} beads, fraction {st['packing_fraction']:.4f}, "
                   f"{st['n_bonds']} bonds, bond/bead area "
                   f"{100 * st['bond_bead_area_ratio']:.2f} %, cement coat "
                   f"{1e3 * st['cement_coat_mm']:.1f} µm, "
                   f"wall beads b/r/t/l {w['bottom']}/{w['right']}/{w['top']}/{w['left']}",
                   fontsize=10)
    return fig


def plot_mesh(path: str | Path, window: tuple | None = None, title: str | None = None,
              ax: Axes | None = None) -> Figure:
    """Figures 3 / 8: a gmsh mesh with beads grey, bonds red, labelled curves coloured.

    Parameters
    ----------
    path : path-like
        An MSH 2.2 file from :func:`cemgran.meshing.mesh_stage`.
    window : (x0, x1, y0, y1), optional
        Zoom window in mm (the whole mesh when omitted).
    title : str, optional
    ax : Axes, optional
        Where to draw; default a new figure.
    """
    from ..meshing import BOND_TAG0, read_msh

    m = read_msh(path)
    fig, ax = figure_and_axes(ax, (12, 4.8) if window is None else (8, 6))
    tris, ttags, edges, etags = m.triangles, m.triangle_tags, m.edges, m.edge_tags
    if window is not None:
        # Draw only what the window shows (a paper-scale mesh has ~10⁵ triangles).
        x0, x1, y0, y1 = window
        pad = 0.05 * max(x1 - x0, y1 - y0)

        def inside(pts):
            return ((pts[..., 0] > x0 - pad) & (pts[..., 0] < x1 + pad)
                    & (pts[..., 1] > y0 - pad) & (pts[..., 1] < y1 + pad)).any(axis=-1)

        keep = inside(m.nodes[tris])
        tris, ttags = tris[keep], ttags[keep]
        keep = inside(m.nodes[edges])
        edges, etags = edges[keep], etags[keep]
    is_bond = ttags >= BOND_TAG0
    ax.tripcolor(m.nodes[:, 0], m.nodes[:, 1], tris, facecolors=is_bond.astype(float),
                 cmap=ListedColormap(["0.85", "salmon"]),
                 edgecolors="0.35", lw=0.1 if window is None else 0.3)
    for tag, colour in WALL_COLOURS.items():
        sel = etags == tag
        if np.any(sel):
            seg = m.nodes[edges[sel]]
            ax.add_collection(LineCollection(seg, colors=colour, lw=0.8,
                                             label=f"{tag}: {WALL_NAMES[tag]}"))
    ax.set_aspect("equal")
    if window is not None:
        ax.set_xlim(window[0], window[1])
        ax.set_ylim(window[2], window[3])
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.9)
    ax.set_title(title or f"{Path(path).name}: {len(m.triangles)} triangles, "
                 f"{len(m.nodes)} nodes", fontsize=10)
    return fig
