"""Figures of the measurement stage (paper Figures 12, 13, 14a/b, 16) and dv/v diagnostics.

Every function takes plain arrays (or the dicts of :func:`cemgran.dvv.doublet_series`),
draws on the axes given (or a new figure) and returns the figure (:mod:`cemgran.figures`).
Strains are fractions on input and plotted in %; velocities in m/s.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..probing import WAVE_MESH_PHRASES
from . import figure_and_axes, figure_and_panels

__all__ = ["fig12_velocity", "fig13_d_macro", "fig14_doublet", "fig16_anisotropy",
           "mwcs_diagnostic", "stretching_diagnostic", "velocity_spread_mps"]


def _arr(x: Any, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, float)
    if a.ndim != 1 or (n is not None and a.size != n):
        raise ValueError(f"{name}: expected a 1-D array" + (f" of {n} values" if n else "")
                         + f", got shape {a.shape}")
    return a


# The ring of a state probed on another kind of wave mesh: marker, colour, per kind.
RING_STYLES = {"uniform": ("o", "tab:orange"), "state": ("s", "tab:purple"),
               "graded": ("D", "tab:green")}


def _mark_other_wave_meshes(ax, x: np.ndarray, y: np.ndarray, wave_mesh, n: int) -> None:
    """Ring the states probed on another kind of wave mesh than the first state's (bamg
    refused their re-mesh), so that a jump there is not read as physics alone; each
    kind of mesh its own ring."""
    if wave_mesh is None:
        return
    kinds = list(wave_mesh)
    if len(kinds) != n:
        raise ValueError(f"wave_mesh: expected {n} values, got {len(kinds)}")
    other = np.array([k is not None and kinds[0] is not None and k != kinds[0] for k in kinds])
    for kind in sorted({k for k, o in zip(kinds, other) if o}):
        sel = other & np.array([k == kind for k in kinds])
        marker, colour = RING_STYLES.get(kind, ("h", "tab:gray"))
        ax.plot(x[sel], y[sel], marker, ms=10, mfc="none", mec=colour, mew=1.5,
                label=f"probed on {WAVE_MESH_PHRASES.get(kind, kind)} "
                      f"(bamg refused the {kinds[0]} one)")


def velocity_spread_mps(rows: Sequence[Mapping]) -> np.ndarray:
    """The spread of V over the receivers, m/s: σ_V = V σ_t / t of each state.

    ``rows`` are the states of ``analysis.json`` (:func:`cemgran.measure.probe_velocity`):
    ``V_mps`` is the thickness over ``tof_us``, the time of flight of the summed trace, and
    ``tof_std_us`` the standard deviation of the receivers' own times of flight; to first
    order a spread σ_t of t is a spread V σ_t / t of V. NaN where a row lacks either.
    """
    out = np.full(len(rows), np.nan)
    for i, r in enumerate(rows):
        v, t, st = (r.get(k) for k in ("V_mps", "tof_us", "tof_std_us"))
        if v is not None and t and st is not None:
            out[i] = v * st / t
    return out


def fig12_velocity(strain: Any, velocity_mps: Any, error_mps: Any = None,
                   label: str = "time of flight, summed trace",
                   frequency_MHz: float | None = None, wave_mesh: Any = None,
                   references: dict[str, float] | None = None,
                   ax: Axes | None = None) -> Figure:
    """Figure 12: wave velocity V against the macroscopic strain (with dV/V on the right).

    Parameters
    ----------
    strain : array of float
        ε_macro of each state (fraction).
    velocity_mps : array of float
        V of each state, m/s.
    error_mps : array of float, optional
        Half-height of each state's error bar, m/s: the spread over the receivers
        (:func:`velocity_spread_mps`); NaN draws no bar.
    label : str
        The legend entry of V.
    frequency_MHz : float, optional
        The pulse's frequency, for the title.
    wave_mesh : sequence of str, optional
        One label per state (e.g. ``"graded"``, ``"uniform"``): rings the states probed on
        another kind of wave mesh than the first state's.
    references : dict, optional
        Kind of wave mesh → V (m/s) of the initial state probed on it, drawn at zero strain
        in that kind's ring: the reference of those states' dV/V.
    ax : Axes, optional
        Where to draw (a dV/V axis is added on its right); default a new figure.
    """
    e = _arr(strain, "strain")
    v = _arr(velocity_mps, "velocity_mps", e.size)
    fig, ax = figure_and_axes(ax, (5.5, 4.3))
    yerr = None if error_mps is None else _arr(error_mps, "error_mps", e.size)
    if yerr is not None and np.any(yerr < 0):
        raise ValueError(f"error_mps = {yerr.tolist()} is invalid; allowed: >= 0 (or NaN)")
    if yerr is not None:
        label += "; bars: ±V σ_t/t over the receivers"
    ax.errorbar(100 * e, v, yerr=yerr, fmt="o-", color="k", ms=4, capsize=2, label=label)
    _mark_other_wave_meshes(ax, 100 * e, v, wave_mesh, e.size)
    for kind, v_ref in sorted((references or {}).items()):
        marker, colour = RING_STYLES.get(kind, ("h", "tab:gray"))
        ax.plot([0.0], [v_ref], marker, ms=7, color=colour, alpha=0.8,
                label=f"initial state on {WAVE_MESH_PHRASES.get(kind, kind)}: "
                      f"{v_ref:.0f} m/s (their dV/V reference)")
    ax.set_xlabel(r"$\varepsilon_{macro}$ (%)")
    ax.set_ylabel("V (m/s)")
    title = "Velocity during loading"
    if frequency_MHz is not None:
        title += f" ({1e3 * frequency_MHz:g} kHz pulse)"
    ax.set_title(title)
    ax2 = ax.twinx()
    lo, hi = ax.get_ylim()
    ax2.set_ylim(100 * (lo / v[0] - 1), 100 * (hi / v[0] - 1))
    ax2.set_ylabel("dV/V against the first state (%)" if references else "dV/V (%)")
    # below the axes: the error bars reach into every corner of the panel
    handles, labels = ax.get_legend_handles_labels()
    first = labels.index(label)                       # V before the rings
    order = [first] + [i for i in range(len(labels)) if i != first]
    ax.legend([handles[i] for i in order], [labels[i] for i in order], loc="upper center",
              bbox_to_anchor=(0.5, -0.16), fontsize=7, frameon=False)
    ax.grid(alpha=0.3)
    return fig


def fig13_d_macro(strain: Any, d_macro: Any, d_ave: Any = None, error: Any = None,
                  wave_mesh: Any = None, ax: Axes | None = None) -> Figure:
    """Figure 13: macroscopic damage d_macro (eq. 1) against strain; d_ave beside it.

    Parameters
    ----------
    strain, d_macro : array of float
        ε_macro and d_macro of each state (fractions; plotted in %).
    d_ave : array of float, optional
        The quasi-static mean damage of each state, on a right axis.
    error : array of float, optional
        Half-height of d_macro's error bars (fraction).
    wave_mesh : sequence of str, optional
        As in :func:`fig12_velocity`.
    ax : Axes, optional
        Where to draw; default a new figure.
    """
    e = _arr(strain, "strain")
    d = _arr(d_macro, "d_macro", e.size)
    fig, ax = figure_and_axes(ax, (5.5, 3.8))
    yerr = None if error is None else 100 * _arr(error, "error", e.size)
    ax.errorbar(100 * e, 100 * d, yerr=yerr, fmt="s-", color="tab:red", ms=4, capsize=2,
                label=r"$d_{macro}$ (wave probing)")
    _mark_other_wave_meshes(ax, 100 * e, 100 * d, wave_mesh, e.size)
    ax.set_xlabel(r"$\varepsilon_{macro}$ (%)")
    ax.set_ylabel(r"$d_{macro}$ (%)")
    if d_ave is not None:
        da = _arr(d_ave, "d_ave", e.size)
        ax2 = ax.twinx()
        ax2.plot(100 * e, 100 * da, "o--", color="tab:blue", ms=3,
                 label=r"$d_{ave}$ (quasi-static)")
        ax2.set_ylabel(r"$d_{ave}$ (%)", color="tab:blue")
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(da > 0, d / da, np.nan)
        if np.any(np.isfinite(r)):
            k = int(np.nanargmax(e * np.isfinite(r)))
            ax.set_title(rf"$d_{{macro}}/d_{{ave}}$ = {r[k]:.0f} at "
                         rf"$\varepsilon$ = {100 * e[k]:.2f} %", fontsize=9)
    # one legend, with the d_ave of the right axis
    handles = ax.get_legend_handles_labels()[0]
    if d_ave is not None:
        handles += ax2.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def fig14_doublet(rows: Sequence[Mapping], tof_stats: Mapping[str, Any] | None = None,
                  tof_summed: Mapping[str, Any] | None = None, x: str = "strain",
                  axes: Sequence[Axes] | None = None) -> Figure:
    """Figure 14: (a) thickness δl and delay δt changes, (b) velocity changes.

    Parameters
    ----------
    rows : list of dict
        Output of :func:`cemgran.dvv.doublet_series` (accumulated ``dl``, ``dt``, ``dv``,
        ``error``).
    tof_stats, tof_summed : dict, optional
        ``{"strain": [...], "dv": [...]}`` (and optional ``"error"``): velocity changes
        from the mean time of flight over receivers and from the summed trace.
    x : {"strain", "step"}
        Abscissa: macroscopic strain (%) or quasi-static step index.
    axes : pair of Axes, optional
        Where panels (a) and (b) go; default a new figure.
    """
    if x not in ("strain", "step"):
        raise ValueError(f"x = {x!r} is invalid; allowed: 'strain', 'step'")
    xs = np.array([100 * r["strain"] if x == "strain" else r["index"] for r in rows], float)
    dl = np.array([r["dl"] for r in rows])
    dt = np.array([r["dt"] for r in rows])
    dv = np.array([r["dv"] for r in rows])
    err = np.array([r["error"] for r in rows])
    xl = r"$\varepsilon_{macro}$ (%)" if x == "strain" else "quasi-static step"
    fig, (a, b) = figure_and_panels(axes, (9.5, 3.8), 1, 2)
    a.plot(xs, 100 * dl, "o-", color="tab:red", ms=4, label=r"$\delta l$ (thickness)")
    a.errorbar(xs, 100 * dt, yerr=100 * err, fmt="s-", color="tab:blue", ms=4, capsize=2,
               label=r"$\delta t$ (doublet)")
    a.set_xlabel(xl)
    a.set_ylabel("relative change (%)")
    a.set_title("(a) thickness and delay changes", fontsize=10)
    a.legend(fontsize=8)
    b.errorbar(xs, 100 * dv, yerr=100 * err, fmt="o-", color="k", ms=4, capsize=2,
               label=r"doublet $\delta v = \delta l - \delta t$")
    for d, color, lab in ((tof_stats, "tab:red", "time of flight, statistics"),
                          (tof_summed, "tab:blue", "time of flight, summed trace")):
        if d is None:
            continue
        sx = np.asarray(d["strain"], float)
        xx = 100 * sx if x == "strain" else np.arange(sx.size)
        ye = None if d.get("error") is None else 100 * np.asarray(d["error"], float)
        b.errorbar(xx, 100 * np.asarray(d["dv"], float), yerr=ye, fmt="^--", color=color,
                   ms=4, capsize=2, label=lab)
    b.set_xlabel(xl)
    b.set_ylabel(r"$\delta v$ (%)")
    b.set_title("(b) velocity changes", fontsize=10)
    b.legend(fontsize=8)
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.axhline(0, color="0.6", lw=0.6)
    return fig


def fig16_anisotropy(strain: Any, dvx_over_vx: Any, dvy_over_vy: Any, strain_y: Any = None,
                     wave_mesh_x: Any = None, wave_mesh_y: Any = None,
                     ax: Axes | None = None) -> Figure:
    """Figure 16: dVx/Vx and dVy/Vy (relative to their initial values) against strain.

    ``strain_y`` gives the y probes' strains when they differ from the x probes';
    ``wave_mesh_x``, ``wave_mesh_y`` ring the states probed on another wave mesh, as in
    :func:`fig12_velocity`; ``ax``: where to draw (default a new figure)."""
    e = _arr(strain, "strain")
    ey = e if strain_y is None else _arr(strain_y, "strain_y")
    fx = _arr(dvx_over_vx, "dvx_over_vx", e.size)
    fy = _arr(dvy_over_vy, "dvy_over_vy", ey.size)
    fig, ax = figure_and_axes(ax, (5.5, 4.4))
    ax.plot(100 * e, 100 * fx, "o-", color="tab:red", ms=4, label=r"$dV_x/V_x$")
    ax.plot(100 * ey, 100 * fy, "s-", color="tab:blue", ms=4, label=r"$dV_y/V_y$")
    _mark_other_wave_meshes(ax, 100 * e, 100 * fx, wave_mesh_x, e.size)
    _mark_other_wave_meshes(ax, 100 * ey, 100 * fy, wave_mesh_y, ey.size)
    ax.axhline(0, color="0.6", lw=0.6)
    ax.set_xlabel(r"$\varepsilon_{macro}$ (%)")
    ax.set_ylabel("relative velocity change (%)")
    ax.set_title("Induced anisotropy (compression along x)", fontsize=10)
    handles = dict(zip(*reversed(ax.get_legend_handles_labels())))   # one entry a label
    # below the axes: the two curves fill the panel from corner to corner
    ax.legend(list(handles.values()), list(handles.keys()), fontsize=8, loc="upper center",
              bbox_to_anchor=(0.5, -0.17), ncol=2, frameon=False)
    ax.grid(alpha=0.3)
    return fig


def mwcs_diagnostic(result: Any, axes: Sequence[Axes] | None = None) -> Figure:
    """δt(t) per window with errors, the fit through the origin (top), and the coherence
    (bottom) of a :func:`cemgran.dvv.mwcs` result; ``axes``: where the two panels go."""
    d = result.details
    t = np.asarray(d.get("lapse", d["times"]), float)
    dt = np.asarray(d["dt"], float)
    err = np.asarray(d["dt_error"], float)
    used = np.asarray(d["used"], bool)
    fig, (a, b) = figure_and_panels(axes, (6.5, 5), 2, 1)
    a.errorbar(t[used], dt[used], yerr=err[used], fmt="o", ms=3, color="k", label="used")
    if (~used).any():
        a.plot(t[~used], dt[~used], "x", color="0.6", label="left out")
    tt = np.linspace(0, t.max(), 50)
    a.plot(tt, d["dt_over_t"] * tt + d.get("intercept", 0.0), "-", color="tab:red",
           label=rf"$\delta t/t$ = {d['dt_over_t']:.3e}; dv/v = {result.dvv:.3e} "
                 rf"± {result.error:.1e}")
    a.set_ylabel(r"$\delta t$ (time unit)")
    a.legend(fontsize=7)
    a.grid(alpha=0.3)
    b.plot(t, d["window_coherence"], "o-", ms=3, color="tab:blue")
    b.axhline(result.params.get("min_coherence", 0), color="tab:red", lw=0.8, ls="--")
    b.set_ylim(0, 1.02)
    b.set_xlabel("lapse time (time unit)")
    b.set_ylabel("mean coherence")
    b.grid(alpha=0.3)
    return fig


def stretching_diagnostic(result: Any, ax: Axes | None = None) -> Figure:
    """Correlation coefficient against the trial stretch, with the refined maximum, of a
    :func:`cemgran.dvv.stretching` result; ``ax``: where to draw (default a new figure)."""
    if getattr(result, "definition", "ratio") != "ratio":
        result = result.converted("ratio")           # the trial stretches are ratios
    d = result.details
    fig, ax = figure_and_axes(ax, (5.5, 3.5))
    ax.plot(100 * np.asarray(d["eps_grid"]), d["cc_grid"], "-", color="k", lw=1)
    ax.axvline(100 * result.dvv, color="tab:red", lw=0.8)
    ax.set_xlabel(r"trial stretch $\varepsilon$ = dv/v (%)")
    ax.set_ylabel("correlation coefficient")
    ax.set_title(rf"dv/v = {100 * result.dvv:.4f} % ± {100 * result.error:.1e} %, "
                 rf"cc = {result.cc:.4f}", fontsize=9)
    ax.grid(alpha=0.3)
    return fig
