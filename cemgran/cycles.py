"""Unload-reload cycles: the static unloading modulus and the static damage it gives.

With ``loading.cycles`` the loading program unloads the sample at each listed strain and
reloads it (``docs/cycles.md``); the curve's ``branch`` (0 loading, 1 unloading,
2 reloading) and ``cycle`` columns say which rows are which (``curve/branch``,
``curve/cycle`` of ``loading.h5``). This module measures, per cycle:

* ``M_unload``, MPa: the slope of the unloading branch, σ_macro against the logarithmic
  strain ``e = -ln(1 - ε)``, fitted by least squares over the last rows of the branch
  (:func:`unloading_modulus`, which says which and why);
* ``d_static = 1 - M_unload / M0`` (:func:`static_damage`), ``M0`` the initial modulus in
  the same strain measure (:func:`initial_log_modulus`);

and joins them with ``d_ave`` (the bonds' average damage at the cycle's start) and
``d_macro`` (eq. 1, from the waves of the state probed at the cycle's start) against the
strain (:func:`cycle_table`): which damage does a wave measure?

Why the logarithmic strain: the hypo-elastic law integrates the Jaumann rate, so an
elastic branch of an oedometric block is linear in ``e``, with the slope (1 − d)(λ + 2μ)
whatever the strain; against the engineering strain its slope is that over (1 − ε), a
bias of ε on d_static (1.6 % at the paper's final strain, more than its d_ave).

Stresses are σ_macro, MPa, compression positive (:func:`cemgran.store.macro_stress`);
strains are fractions, compression positive.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import state_name
from .loading import BRANCH_LOADING, BRANCH_RELOADING, BRANCH_UNLOADING, initial_modulus

__all__ = ["CycleBranch", "cycle_branches", "cycle_table", "cycles_markdown",
           "default_fit_rows", "initial_log_modulus", "loading_cycle_table",
           "log_strain", "read_cycle_curve", "static_damage", "unloading_modulus"]


def loading_rows(curve) -> np.ndarray:
    """Which rows of a loading curve are on the monotonic loading (``branch == 0``).

    ``curve`` is ``loading.h5``'s ``curve`` group, or any mapping of its columns; a curve
    without a ``branch`` column (no cycles, or written before them) is all loading. The
    readers that interpolate along the strain keep these rows: inside a cycle the strain
    goes back and forth.
    """
    n = len(curve["strain"])
    if "branch" not in curve:
        return np.ones(n, dtype=bool)
    return np.asarray(curve["branch"][()]) == BRANCH_LOADING


def log_strain(strain) -> np.ndarray:
    """The logarithmic strain ``-ln(1 - ε)`` of engineering strains ε (fractions, < 1)."""
    eps = np.asarray(strain, dtype=float)
    if np.any(~np.isfinite(eps)) or np.any(eps >= 1):
        raise ValueError(f"strain = {strain!r} is invalid; allowed: finite, < 1")
    return -np.log1p(-eps)


@dataclass(frozen=True)
class CycleBranch:
    """The rows of one cycle of a loading curve.

    Attributes
    ----------
    index : int
        The cycle's index in ``loading.cycles``.
    start_strain, start_stress : float
        The row the cycle starts from (committed before unloading): strain (fraction) and
        σ_macro (MPa).
    start_d_ave : float
        d_ave of that row (fraction).
    unload_strain, unload_stress : ndarray
        The unloading rows, from the top down.
    reload_strain, reload_stress : ndarray
        The reloading rows, from the bottom up.
    """

    index: int
    start_strain: float
    start_stress: float
    start_d_ave: float
    unload_strain: np.ndarray
    unload_stress: np.ndarray
    reload_strain: np.ndarray
    reload_stress: np.ndarray


def cycle_branches(strain, stress, branch, cycle, d_ave=None) -> list[CycleBranch]:
    """Split a loading curve into its cycles.

    Parameters
    ----------
    strain, stress : array_like
        The curve's rows: strain (fraction) and σ_macro (MPa, compression positive).
    branch, cycle : array_like of int
        Each row's branch code and cycle index (−1 off the cycles), as ``curve/branch``
        and ``curve/cycle``.
    d_ave : array_like, optional
        The rows' average damage (fraction); NaN in the result without it.

    Returns
    -------
    list of CycleBranch
        One per cycle with a start row and at least one unloading row, in index order.
    """
    strain, stress = np.asarray(strain, float), np.asarray(stress, float)
    branch, cycle = np.asarray(branch, int), np.asarray(cycle, int)
    d_ave = np.full(len(strain), np.nan) if d_ave is None else np.asarray(d_ave, float)
    if not (len(strain) == len(stress) == len(branch) == len(cycle) == len(d_ave)):
        raise ValueError("strain, stress, branch, cycle and d_ave must have one value a row "
                         f"(got {len(strain)}, {len(stress)}, {len(branch)}, {len(cycle)}, "
                         f"{len(d_ave)})")
    out = []
    for i in sorted(set(cycle[cycle >= 0].tolist())):
        start = np.nonzero((cycle == i) & (branch == BRANCH_LOADING))[0]
        down = (cycle == i) & (branch == BRANCH_UNLOADING)
        up = (cycle == i) & (branch == BRANCH_RELOADING)
        if len(start) == 0 or not down.any():
            continue            # a loading stopped before this cycle unloaded
        k = start[-1]
        out.append(CycleBranch(i, float(strain[k]), float(stress[k]), float(d_ave[k]),
                               strain[down], stress[down], strain[up], stress[up]))
    return out


def default_fit_rows(n_rows: int) -> int:
    """The unloading rows :func:`unloading_modulus` fits by default: the lower half of the
    branch, rounded up, at least 2 (a slope needs two)."""
    return max(2, math.ceil(n_rows / 2))


def unloading_modulus(strain, stress, n_fit: int | None = None) -> float:
    """The static unloading modulus M_unload, MPa, of one unloading branch.

    The least-squares slope of σ_macro against the logarithmic strain over the last
    ``n_fit`` unloading rows: the bottom of the branch, where the flow that the turn of the
    load sets off in the bonds at yield has died down. In a packing the stress path of a
    bond at yield turns rather than reverses when the wall goes back, so the bond flows,
    and damages, on the upper branch; the top of the branch falls faster than an elastic
    unloading would. Measured on ``small`` at 0.8 % (4 rows down): the slope between
    successive rows is 32.7 (from the start), 22.2, 16.8 and 14.4 GPa while d_ave grows by
    0.062, 0.034, 0.020 and 0.015 points of % a row, with no wall contact opening (the
    wall beads rest on the walls from the start: ``packing.wall_contact_fraction``). On
    ``paper`` at 0.4 % the branch is straight below its first increment (16.8, 15.3, 15.2,
    15.1 GPa). On the rate-independent block every row gives the same slope.

    Parameters
    ----------
    strain, stress : array_like
        The unloading rows from the top down (fractions, MPa).
    n_fit : int, optional
        Unloading rows fitted, from the bottom up; 2 to their number; default
        :func:`default_fit_rows`.

    Returns
    -------
    float
        M_unload, MPa.
    """
    strain, stress = np.asarray(strain, float), np.asarray(stress, float)
    if len(strain) == 0 or len(strain) != len(stress):
        raise ValueError(f"strain and stress must be unloading rows of equal length (got "
                         f"{len(strain)} and {len(stress)})")
    if n_fit is None:
        n_fit = min(default_fit_rows(len(strain)), len(strain))
    if not (isinstance(n_fit, (int, np.integer)) and 2 <= n_fit <= len(strain)):
        raise ValueError(f"n_fit = {n_fit!r} is invalid; allowed: an integer from 2 to "
                         f"the {len(strain)} unloading rows")
    e, s = log_strain(strain[-n_fit:]), stress[-n_fit:]
    if np.ptp(e) <= 0:
        raise ValueError(f"the unloading rows from strain {strain[0]:g} do not move the "
                         "strain: no slope")
    return float(np.polyfit(e, s, 1)[0])


def initial_log_modulus(strain, stress, n_plastic, branch=None, max_points: int = 10) -> float:
    """M0, MPa: the slope through the origin of σ_macro against the logarithmic strain over
    the elastic start of the loading rows (before the first plastic bond, at most
    ``max_points``), as :func:`cemgran.loading.initial_modulus` does with ε.

    Parameters
    ----------
    strain, stress, n_plastic : array_like
        The curve's rows after the initial state (fractions, MPa, counts).
    branch : array_like of int, optional
        The rows' branch codes: only loading rows count.
    max_points : int
    """
    strain, stress = np.asarray(strain, float), np.asarray(stress, float)
    n_plastic = np.asarray(n_plastic, float)
    if branch is not None:
        keep = np.asarray(branch) == BRANCH_LOADING
        strain, stress, n_plastic = strain[keep], stress[keep], n_plastic[keep]
    keep = strain > 0
    return initial_modulus(log_strain(strain[keep]), stress[keep], n_plastic[keep],
                           max_points=max_points)


def static_damage(m_unload, m0: float):
    """``d_static = 1 - M_unload / M0`` (fraction).

    Parameters
    ----------
    m_unload : float or array_like
        Unloading moduli, MPa.
    m0 : float
        The initial modulus, MPa, > 0, in the same strain measure.
    """
    if not (math.isfinite(m0) and m0 > 0):
        raise ValueError(f"m0 = {m0!r} is invalid; allowed: a positive modulus (MPa)")
    d = 1.0 - np.asarray(m_unload, float) / m0
    return float(d) if d.ndim == 0 else d


def cycle_table(branches: Sequence[CycleBranch], m0: float,
                velocity_rows: Iterable[dict] | None = None,
                n_fit: int | None = None, strain_tol: float = 1e-9) -> list[dict]:
    """One row per cycle: strain, M_unload, d_static, d_ave and d_macro.

    Parameters
    ----------
    branches : sequence of CycleBranch
        From :func:`cycle_branches`.
    m0 : float
        The initial modulus, MPa (:func:`initial_log_modulus`).
    velocity_rows : iterable of dict, optional
        Rows of :func:`cemgran.measure.velocity_table` (``name``, ``strain``,
        ``d_macro``): the one of the state stored at the cycle's start (named as
        :func:`cemgran.config.state_name` names the cycle strain) gives d_macro; None
        where that state was not probed.
    n_fit : int, optional
        Unloading rows fitted (:func:`unloading_modulus`).
    strain_tol : float
        How close, as a fraction, a velocity row's strain must be to a cycle's to stand for
        it when its name does not match.

    Returns
    -------
    list of dict
        ``cycle``, ``strain`` (the start row's, fraction), ``state`` (the name of the state
        at the start), ``M_unload_MPa``, ``M0_MPa``, ``d_static``, ``d_ave``, ``d_macro``
        (None unprobed), ``bottom_strain`` and ``bottom_stress_fraction`` (the bottom's
        σ_macro over the start's), ``reload_stress_fraction`` (the σ_macro the reloading
        ends at, back at the start's strain, over the start's: 1 for an elastic cycle,
        below where the cycle flowed or damaged; NaN before the reloading), ``n_fit``.
    """
    rows = list(velocity_rows or [])
    out = []
    for b in branches:
        m = unloading_modulus(b.unload_strain, b.unload_stress, n_fit=n_fit)
        name = state_name(b.start_strain)
        probed = [r for r in rows if r.get("name") == name
                  or abs(float(r.get("strain", math.nan)) - b.start_strain) <= strain_tol]
        d_macro = probed[0].get("d_macro") if probed else None
        out.append({
            "cycle": b.index, "strain": b.start_strain, "state": name,
            "M_unload_MPa": m, "M0_MPa": float(m0), "d_static": static_damage(m, m0),
            "d_ave": b.start_d_ave, "d_macro": None if d_macro is None else float(d_macro),
            "bottom_strain": float(b.unload_strain[-1]),
            "bottom_stress_fraction": (float(b.unload_stress[-1] / b.start_stress)
                                       if b.start_stress else math.nan),
            "reload_stress_fraction": (float(b.reload_stress[-1] / b.start_stress)
                                       if b.start_stress and len(b.reload_stress)
                                       else math.nan),
            "n_fit": n_fit if n_fit is not None else default_fit_rows(len(b.unload_strain)),
        })
    return out


def read_cycle_curve(path: str | Path) -> dict[str, np.ndarray | float]:
    """The arrays of ``loading.h5`` the cycles need (the one I/O function here).

    Returns
    -------
    dict
        ``strain``, ``stress`` (σ_macro, MPa, compression positive), ``d_ave``,
        ``n_plastic_bonds``, ``branch``, ``cycle`` (one value a row, the initial state
        first) and ``M0_MPa`` (:func:`initial_log_modulus`); a loading without cycles has
        every branch 0 and every cycle −1.
    """
    import h5py

    from .store import macro_stress

    with h5py.File(path, "r") as f:
        c = f["curve"]
        strain = c["strain"][:]
        out = {"strain": strain, "stress": macro_stress(f), "d_ave": c["d_ave"][:],
               "n_plastic_bonds": c["n_plastic_bonds"][:],
               "branch": c["branch"][:] if "branch" in c else np.zeros(len(strain), int),
               "cycle": c["cycle"][:] if "cycle" in c else np.full(len(strain), -1)}
    out["M0_MPa"] = initial_log_modulus(out["strain"][1:], out["stress"][1:],
                                        out["n_plastic_bonds"][1:], out["branch"][1:])
    return out


def loading_cycle_table(path: str | Path, velocity_rows: Iterable[dict] | None = None,
                        n_fit: int | None = None) -> list[dict]:
    """:func:`cycle_table` of a run's ``loading.h5`` (empty without cycles).

    Parameters
    ----------
    path : path-like
        The ``loading.h5``.
    velocity_rows : iterable of dict, optional
        The run's :func:`cemgran.measure.velocity_table` rows along the loading axis, for
        d_macro.
    n_fit : int, optional
        Unloading rows fitted (:func:`unloading_modulus`).
    """
    c = read_cycle_curve(path)
    branches = cycle_branches(c["strain"], c["stress"], c["branch"], c["cycle"], c["d_ave"])
    return cycle_table(branches, float(c["M0_MPa"]), velocity_rows, n_fit=n_fit)


def cycles_markdown(rows: Sequence[dict]) -> str:
    """The cycle table as Markdown (strains and damages in %, moduli in GPa); "" without
    cycles."""
    if not rows:
        return ""

    def pct(v):
        return "—" if v is None else f"{100 * v:.3f}"

    out = ["## Unload-reload cycles", "",
           f"M0 = {rows[0]['M0_MPa'] / 1e3:.3f} GPa (log strain); M_unload fitted to the "
           "lower half of each unloading branch (docs/cycles.md).", "",
           "| cycle | strain (%) | M_unload (GPa) | d_static (%) | d_macro (%) | d_ave (%) | "
           "bottom strain (%) | bottom / start stress | reloaded / start stress |",
           "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r['cycle']} | {100 * r['strain']:.3f} | {r['M_unload_MPa'] / 1e3:.3f} "
                   f"| {pct(r['d_static'])} | {pct(r['d_macro'])} | {pct(r['d_ave'])} | "
                   f"{100 * r['bottom_strain']:.3f} | {r['bottom_stress_fraction']:.3f} | "
                   f"{r['reload_stress_fraction']:.3f} |")
    return "\n".join(out) + "\n"
