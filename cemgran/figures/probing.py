"""Figures of the wave probing (Figures 9, 10 and 11 of the paper).

Each function reads ``probe.h5`` files written by :func:`cemgran.probing.probe_stage`, draws
on the axes or figure given (or a new figure) and returns the figure. Stresses are in MPa,
times in µs, positions in mm; the sign convention is that of the probe files (tension > 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from ..probing import bead_gathers, read_freefem_mesh, read_probe, summed_trace
from . import figure_and_axes, new_figure

STATE_COLOURS = ("black", "tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple")


def _label(attrs: dict) -> str:
    return (f"{attrs['state']} (ε = {100 * attrs['strain']:.2f} %), "
            f"{attrs['frequency_MHz']:g} MHz")


def default_receiver(receiver_bead: np.ndarray) -> int:
    """The receiver at the middle of the widest bead contact on the reception wall."""
    gathers = bead_gathers(receiver_bead)
    if not gathers:
        return len(receiver_bead) // 2
    widest = max(gathers.values(), key=len)
    return int(widest[len(widest) // 2])


def plot_snapshots(rows: Sequence[Sequence[str | Path]], time_us: float | None = None,
                   fig: Figure | None = None) -> Figure:
    """Figure 9: snapshots of the normal stress σ_yy (σ_xx) in the whole sample.

    Parameters
    ----------
    rows : list of lists of probe.h5 paths
        One row per frequency, one column per state (e.g. undamaged, damaged); every probe
        must have been run with ``snapshots_us``.
    time_us : float, optional
        Time of the snapshot shown (the nearest stored), µs; default the first stored.
    fig : Figure, optional
        An empty figure to draw into (one panel per probe); default a new one.
    """
    if not rows or not all(rows):
        raise ValueError(f"rows: expected rows of probe.h5 paths, none empty; got {rows!r}")
    nr, nc = len(rows), max(len(r) for r in rows)
    if fig is None:
        fig = new_figure((5.2 * nc, 2.2 * nr + 0.6))
    axes = fig.subplots(nr, nc, squeeze=False)
    for i, row in enumerate(rows):
        panels = []
        for path in row:
            pr = read_probe(path)
            snaps = pr.get("snapshots") or []
            if not snaps:
                raise ValueError(f"{path} holds no snapshot: probe with snapshots_us=(...)")
            k = 0 if time_us is None else int(np.argmin([abs(t - time_us) for t, _ in snaps]))
            xy, tri, _ = read_freefem_mesh(Path(path).parent / "wave_mesh.msh")
            panels.append((pr["attrs"], snaps[k][0], xy, tri, snaps[k][1]))
        vmax = max(np.percentile(np.abs(p[4]), 99.5) for p in panels) or 1.0
        for j, (attrs, t, xy, tri, vals) in enumerate(panels):
            ax = axes[i, j]
            pc = ax.tripcolor(xy[:, 0], xy[:, 1], tri, facecolors=vals, cmap="RdBu_r",
                              vmin=-vmax, vmax=vmax, shading="flat", rasterized=True)
            ax.set_aspect("equal")
            ax.set_title(f"{_label(attrs)}, t = {t:.2f} µs", fontsize=8)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
            d = attrs["direction"]
            fig.colorbar(pc, ax=ax, shrink=0.8, label=f"σ_{d}{d} (MPa)")
        for j in range(len(panels), nc):
            axes[i, j].axis("off")
    return fig


def plot_gather(path: str | Path, receiver: int | None = None, tmax_us: float | None = None,
                fig: Figure | None = None) -> Figure:
    """Figure 10: (a) the traces along the reception wall, (b) their sum.

    Above the gather, the reception wall (bead contacts in alternating greys, bonds red,
    voids white) with a green arrow inside the strip on the receiver of Figure 11; beside
    it the gather's colour scale (the normal stress along the probing direction, MPa).

    Parameters
    ----------
    path : path-like
        A probe.h5.
    receiver : int, optional
        Receiver marked by the green arrow (the one of Figure 11); default: the middle of
        the widest bead contact.
    tmax_us : float, optional
        End of the time axis, µs; default the end of the record.
    fig : Figure, optional
        An empty figure to draw into; default a new one.
    """
    pr = read_probe(path)
    a, t, tr = pr["attrs"], pr["time"], pr["traces"]
    pos, bead = pr["receiver_position"], pr["receiver_bead"]
    region = pr["receiver_region"]
    rec = default_receiver(bead) if receiver is None else int(receiver)
    if not 0 <= rec < len(pos):
        raise ValueError(f"receiver = {receiver!r} is invalid; allowed: 0 to {len(pos) - 1}")
    tmax = tmax_us or t[-1]
    if fig is None:
        fig = new_figure((10, 5.8))
    # columns: the gather, its colour bar, the summed trace
    gs = fig.add_gridspec(2, 3, width_ratios=(4, 0.12, 1), height_ratios=(1, 12))
    ax_w = fig.add_subplot(gs[0, 0])
    ax = fig.add_subplot(gs[1, 0], sharex=ax_w)
    ax_c = fig.add_subplot(gs[1, 1])
    ax_s = fig.add_subplot(gs[1, 2], sharey=ax)
    colour = np.where(bead >= 0, 1 + bead % 2, np.where(region > 0, 3, 0))
    cmap = ListedColormap(["white", "0.55", "0.8", "tab:red"])
    step = pos[1] - pos[0] if len(pos) > 1 else 1.0
    extent_x = (pos[0] - step / 2, pos[-1] + step / 2)
    ax_w.imshow(colour[None, :], aspect="auto", cmap=cmap, vmin=-0.5, vmax=3.5,
                extent=(*extent_x, 0, 1), interpolation="nearest")
    # inside the strip (its data run 0 to 1), clear of the title above it
    ax_w.annotate("", xy=(pos[rec], 0.05), xytext=(pos[rec], 0.95),
                  arrowprops={"arrowstyle": "->", "color": "tab:green", "lw": 2})
    ax_w.set_ylim(0, 1)
    ax_w.set_yticks([])
    ax_w.tick_params(bottom=False, labelbottom=False)
    n_beads = len(bead_gathers(bead))
    ax_w.set_title(f"(a) {_label(a)}: {len(pos)} receivers, {n_beads} beads; "
                   f"green arrow: receiver at {pos[rec]:.2f} mm", fontsize=9)
    vmax = np.percentile(np.abs(tr), 99.5) or 1.0
    im = ax.imshow(tr.T, aspect="auto", cmap="seismic", vmin=-vmax, vmax=vmax, origin="upper",
                   extent=(*extent_x, t[-1], t[0]), interpolation="nearest", rasterized=True)
    ax.set_ylim(tmax, 0)
    ax.set_xlabel("position along the reception wall (mm)")
    ax.set_ylabel("t (µs)")
    d = a["direction"]
    fig.colorbar(im, cax=ax_c, label=f"σ_{d}{d} (MPa)")
    s = summed_trace(tr, region)
    ax_s.plot(s, t, color="tab:blue", lw=0.8)
    ax_s.axvline(0, color="0.6", lw=0.5)
    ax_s.set_xlabel(f"Σ σ_{d}{d} (MPa)")
    ax_s.set_title("(b) summed", fontsize=9)
    ax_s.tick_params(labelleft=False)
    return fig


def plot_receiver_states(paths: Sequence[str | Path], receiver: int | None = None,
                         position_mm: float | None = None, tmax_us: float | None = None,
                         ax: Axes | None = None) -> Figure:
    """Figure 11: the trace at one position of the reception wall for several states.

    Parameters
    ----------
    paths : probe.h5 paths
        Same frequency and direction, different states (the first is the reference).
    receiver, position_mm : optional
        The receiver (index) or the position along the wall (nearest receiver in every
        probe); default: the middle of the widest bead contact of the first probe.
    tmax_us : float, optional
        End of the time axis, µs.
    ax : Axes, optional
        Where to draw; default a new figure.
    """
    if not paths:
        raise ValueError("paths: expected at least one probe.h5, got none")
    probes = [read_probe(p) for p in paths]
    if position_mm is None:
        first = probes[0]
        r0 = default_receiver(first["receiver_bead"]) if receiver is None else int(receiver)
        position_mm = float(first["receiver_position"][r0])
    fig, ax = figure_and_axes(ax, (9, 3.6))
    for k, pr in enumerate(probes):
        r = int(np.argmin(np.abs(pr["receiver_position"] - position_mm)))
        a = pr["attrs"]
        ax.plot(pr["time"], pr["traces"][r], color=STATE_COLOURS[k % len(STATE_COLOURS)],
                lw=0.8, label=f"ε = {100 * a['strain']:.2f} % ({a['state']})")
    ax.set_xlim(0, tmax_us or max(pr["time"][-1] for pr in probes))
    a0 = probes[0]["attrs"]
    d = a0["direction"]
    ax.set_xlabel("t (µs)")
    ax.set_ylabel(f"σ_{d}{d} (MPa)")
    ax.set_title(f"{a0['frequency_MHz']:g} MHz, receiver at {position_mm:.2f} mm along the "
                 f"reception wall", fontsize=9)
    ax.legend(fontsize=8, frameon=False)
    return fig
