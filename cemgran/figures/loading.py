"""Figures of the quasi-static loading (Figures 4, 5 and 6 of the paper) from loading.h5."""

from __future__ import annotations

from pathlib import Path

import h5py
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.tri import Triangulation

from . import save_figure

PAPER_M0_GPA = 12.6


def _state(f: h5py.File, name: str | None) -> h5py.Group:
    states = f["states"]
    if name is None:  # the last stored state
        name = max(states, key=lambda n: states[n].attrs["strain"])
    if name not in states:
        raise KeyError(f"state {name!r} not in loading.h5; stored: {sorted(states)}")
    return states[name]


def fig4_stress_strain(h5: str | Path, out: str | Path) -> Path:
    """Figure 4: σ_macro and d_ave against ε_macro, the linear fit M0 ε and the stored states.

    (a) the whole curve, (b) a zoom on the low strains (the first plastic and damaged
    bonds marked).
    """
    with h5py.File(h5, "r") as f:
        c = f["curve"]
        e, s, d = c["strain"][:] * 100, c["stress"][:], c["d_ave"][:] * 100
        m0 = float(f.attrs["M0_GPa"])
        e_pl = float(f.attrs["strain_first_plastic"]) * 100
        e_dm = float(f.attrs["strain_first_damage"]) * 100
        states = sorted(float(g.attrs["strain"]) * 100 for g in f["states"].values())
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, zoom in zip(axes, (False, True)):
        emax = e.max() if not zoom else min(e.max(), 3 * max(e_dm if e_dm == e_dm else 0, 0.2))
        sel = e <= emax + 1e-12
        ax.plot(e[sel], s[sel], "k.-", ms=3, lw=1, label="σ_macro")
        # the fit line stops a little above the largest stress, so the curve keeps the axes
        e_fit = min(emax, 1.25 * s[sel].max() / (m0 * 1e3 / 100)) if m0 > 0 else emax
        ef = np.linspace(0, e_fit, 50)
        ax.plot(ef, m0 * 1e3 * ef / 100, "r-", lw=1,
                label=f"linear fit M0 = {m0:.2f} GPa (paper {PAPER_M0_GPA})")
        for st in states:
            if st <= emax:
                ax.axvline(st, color="tab:green", lw=0.7, alpha=0.7)
        if zoom:
            for val, lab in ((e_pl, "first plastic"), (e_dm, "first damage")):
                if val == val:
                    ax.axvline(val, color="0.4", ls="--", lw=0.8)
                    ax.text(val, ax.get_ylim()[1] * 0.05, f" {lab} {val:.3f} %", rotation=90,
                            fontsize=7, va="bottom")
        ax.set_xlabel("ε_macro (%)")
        ax.set_ylabel("σ_macro (MPa)")
        ax2 = ax.twinx()
        ax2.plot(e[sel], d[sel], color="tab:blue", lw=1.2)
        ax2.set_ylabel("d_ave (%)", color="tab:blue")
        ax.set_title("(b) low strains" if zoom else "(a) loading curve")
        ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out)


def _triangulation(g: h5py.Group) -> Triangulation:
    v = g["vertices"][:]
    return Triangulation(v[:, 0], v[:, 1], g["triangles"][:])


def fig5_stress_maps(h5: str | Path, out: str | Path, state: str | None = None) -> Path:
    """Figure 5: von Mises equivalent stress (top) and mean stress (bottom) maps, MPa."""
    from ..loading import von_mises

    with h5py.File(h5, "r") as f:
        g = _state(f, state)
        tri = _triangulation(g)
        s = g["stress"][:].mean(axis=1)
        name, strain = g.name.split("/")[-1], float(g.attrs["strain"])
    vm = von_mises(s)
    mean = (s[:, 0] + s[:, 1] + s[:, 3]) / 3
    fig, axes = plt.subplots(2, 1, figsize=(10, 7.2))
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
    fig.tight_layout()
    return save_figure(fig, out)


def fig6_damage_map(h5: str | Path, out: str | Path, state: str | None = None,
                    n_zoom: int = 4, bond_tag0: int = 100001) -> Path:
    """Figure 6: damage map (top) and zooms on the most damaged bonds coloured by εᵖ."""
    with h5py.File(h5, "r") as f:
        g = _state(f, state)
        tri = _triangulation(g)
        d = g["damage"][:].mean(axis=1)
        ep = g["eps_p"][:].mean(axis=1)
        region = g["region"][:]
        v = g["vertices"][:]
        t = g["triangles"][:]
        bond_d = g["bond_damage"][:]
        name, strain = g.name.split("/")[-1], float(g.attrs["strain"])
    fig = plt.figure(figsize=(11, 7.5))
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
        zx = fig.add_axes([0.06 + i * 0.235, 0.05, 0.2, 0.32])
        zc = zx.tripcolor(tri, facecolors=ep, cmap="viridis", vmin=0,
                          vmax=max(ep[sel].max(), 1e-9))
        zx.set_xlim(box[0], box[1])
        zx.set_ylim(box[2], box[3])
        zx.set_aspect("equal")
        zx.set_title(f"{i + 1}: bond {j}, ∫d = {bond_d[j]:.2e} mm²", fontsize=7)
        zx.tick_params(labelsize=6)
        fig.colorbar(zc, ax=zx, label="εᵖ", shrink=0.8)
    return save_figure(fig, out)


def loading_figures(h5: str | Path, out_dir: str | Path) -> list[Path]:
    """Figures 4, 5, 6 of a run into ``out_dir`` (PNG + PDF)."""
    out_dir = Path(out_dir)
    return [fig4_stress_strain(h5, out_dir / "fig4_stress_strain.png"),
            fig5_stress_maps(h5, out_dir / "fig5_stress_maps.png"),
            fig6_damage_map(h5, out_dir / "fig6_damage.png")]
