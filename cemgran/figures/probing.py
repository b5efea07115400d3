"""Figures of the wave probing (Figures 9, 10 and 11 of the paper).

Each function reads ``probe.h5`` files written by :func:`cemgran.probing.probe_stage` and
writes a PNG (and a PDF beside it). Stresses are in MPa, times in µs, positions in mm;
the sign convention is that of the probe files (tension > 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ..probing import bead_gathers, read_freefem_mesh, read_probe, summed_trace
from . import save_figure

STATE_COLOURS = ("black", "tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple")


def _save(fig, out: str | Path) -> Path:
    return save_figure(fig, out)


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


def plot_snapshots(rows: Sequence[Sequence[str | Path]], out: str | Path,
                   time_us: float | None = None) -> Path:
    """Figure 9: snapshots of the normal stress σ_yy (σ_xx) in the whole sample.

    Parameters
    ----------
    rows : list of lists of probe.h5 paths
        One row per frequency, one column per state (e.g. undamaged, damaged); every probe
        must have been run with ``snapshots_us``.
    out : path-like
        PNG to write.
    time_us : float, optional
        Time of the snapshot shown (the nearest stored); default the first stored.
    """
    nr, nc = len(rows), max(len(r) for r in rows)
    fig, axes = plt.subplots(nr, nc, figsize=(5.2 * nc, 2.2 * nr + 0.6), squeeze=False)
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
    fig.tight_layout()
    return _save(fig, out)


def plot_gather(path: str | Path, out: str | Path, receiver: int | None = None,
                tmax_us: float | None = None) -> Path:
    """Figure 10: (a) the traces along the reception wall, (b) their sum.

    Parameters
    ----------
    path : path-like
        A probe.h5.
    out : path-like
        PNG to write.
    receiver : int, optional
        Receiver marked by the green arrow (the one of Figure 11); default: the middle of
        the widest bead contact.
    tmax_us : float, optional
        End of the time axis.
    """
    pr = read_probe(path)
    a, t, tr = pr["attrs"], pr["time"], pr["traces"]
    pos, bead = pr["receiver_position"], pr["receiver_bead"]
    region = pr["receiver_region"]
    rec = default_receiver(bead) if receiver is None else int(receiver)
    tmax = tmax_us or t[-1]
    fig = plt.figure(figsize=(10, 5.5))
    gs = fig.add_gridspec(2, 2, width_ratios=(4, 1), height_ratios=(1, 12), hspace=0.05,
                          wspace=0.08)
    ax_w = fig.add_subplot(gs[0, 0])
    ax = fig.add_subplot(gs[1, 0], sharex=ax_w)
    ax_s = fig.add_subplot(gs[1, 1], sharey=ax)
    # The reception wall: bead contacts (alternating greys), bonds (red), voids (white).
    colour = np.where(bead >= 0, 1 + bead % 2, np.where(region > 0, 3, 0))
    cmap = plt.matplotlib.colors.ListedColormap(["white", "0.55", "0.8", "tab:red"])
    step = pos[1] - pos[0] if len(pos) > 1 else 1.0
    extent_x = (pos[0] - step / 2, pos[-1] + step / 2)
    ax_w.imshow(colour[None, :], aspect="auto", cmap=cmap, vmin=-0.5, vmax=3.5,
                extent=(*extent_x, 0, 1), interpolation="nearest")
    ax_w.annotate("", xy=(pos[rec], 0), xytext=(pos[rec], 1.9), annotation_clip=False,
                  arrowprops={"arrowstyle": "->", "color": "tab:green", "lw": 2})
    ax_w.set_yticks([])
    ax_w.tick_params(labelbottom=False)
    n_beads = len(bead_gathers(bead))
    ax_w.set_title(f"(a) {_label(a)}: {len(pos)} receivers on the reception wall, "
                   f"{n_beads} beads", fontsize=9)
    vmax = np.percentile(np.abs(tr), 99.5) or 1.0
    ax.imshow(tr.T, aspect="auto", cmap="seismic", vmin=-vmax, vmax=vmax, origin="upper",
              extent=(*extent_x, t[-1], t[0]), interpolation="nearest", rasterized=True)
    ax.set_ylim(tmax, 0)
    ax.set_xlabel("position along the reception wall (mm)")
    ax.set_ylabel("t (µs)")
    s = summed_trace(tr, region)
    ax_s.plot(s, t, color="tab:blue", lw=0.8)
    ax_s.axvline(0, color="0.6", lw=0.5)
    ax_s.set_xlabel("Σ σ (MPa)")
    ax_s.set_title("(b) summed", fontsize=9)
    ax_s.tick_params(labelleft=False)
    return _save(fig, out)


def plot_receiver_states(paths: Sequence[str | Path], out: str | Path,
                         receiver: int | None = None, position_mm: float | None = None,
                         tmax_us: float | None = None) -> Path:
    """Figure 11: the trace at one position of the reception wall for several states.

    Parameters
    ----------
    paths : probe.h5 paths
        Same frequency and direction, different states (the first is the reference).
    out : path-like
        PNG to write.
    receiver, position_mm : optional
        The receiver (index) or the position along the wall (nearest receiver in every
        probe); default: the middle of the widest bead contact of the first probe.
    tmax_us : float, optional
        End of the time axis.
    """
    probes = [read_probe(p) for p in paths]
    if position_mm is None:
        first = probes[0]
        r0 = default_receiver(first["receiver_bead"]) if receiver is None else int(receiver)
        position_mm = float(first["receiver_position"][r0])
    fig, ax = plt.subplots(figsize=(9, 3.6))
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
    fig.tight_layout()
    return _save(fig, out)
