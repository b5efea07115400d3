"""Damage bookkeeping: macroscopic damage from velocities, bond classes, damage vs angle.

* Eq. (1) of the paper: ``d_macro = 1 - (V*/V0)² / (1 - ε*)`` — the P-wave modulus
  ``M = ρ V²`` with the density raised by the compaction, ``ρ0 = (1 - ε) ρ*``.
* ``d_ave``: the integral of the damage over the bonds divided by the sample area.
* Section 4: "x-bonds" have an axis angle in ``[-π/6, π/6]`` modulo π, "y-bonds" in
  ``[π/3, 2π/3]`` modulo π (the rest, ``(π/6, π/3)`` and ``(2π/3, 5π/6)``, are "other");
  ``d_ave^x`` and ``d_ave^y`` are the damage integrals of each class over the sample
  area, so that ``d_ave^x + d_ave^y + d_ave^other = d_ave`` (Figure 15d); Figure 15c is
  the per-bond damage integral against the bond angle.

Angles are radians, measured from the x axis; a bond's angle is that of the line joining
the centres of its two beads (defined modulo π).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "BOND_CLASSES", "bond_angles", "bond_class", "bond_damage_integrals", "class_damage",
    "class_damage_table", "d_ave", "d_macro", "d_macro_error", "damage_angle_histogram",
    "damage_ratio", "d_macro_shear", "fold_angle",
]

BOND_CLASSES = ("x", "y", "other")
_BOND_TAG0 = 100001         # FreeFEM region of bond 0; bond j is 100001 + j (cemgran.meshing)


def d_macro(v: Any, v0: float, strain: Any) -> np.ndarray | float:
    """Macroscopic damage of eq. (1): ``1 - (V/V0)² / (1 - ε)``.

    Parameters
    ----------
    v : float or array
        Velocity at the damaged state (any unit, same as ``v0``).
    v0 : float
        Velocity of the initial state.
    strain : float or array
        Macroscopic strain ε* of the state (fraction, compression positive), < 1.
    """
    v = np.asarray(v, float)
    eps = np.asarray(strain, float)
    if not np.isfinite(v0) or v0 <= 0:
        raise ValueError(f"v0 = {v0!r} is invalid; allowed: a positive velocity")
    if np.any(~np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"v = {v!r} is invalid; allowed: positive finite velocities")
    if np.any(~np.isfinite(eps)) or np.any(eps >= 1):
        raise ValueError(f"strain = {strain!r} is invalid; allowed: finite, < 1")
    d = 1.0 - (v / v0) ** 2 / (1.0 - eps)
    return float(d) if d.ndim == 0 else d


def d_macro_shear(vs: Any, vs0: float, strain: Any) -> np.ndarray | float:
    """Shear macroscopic damage ``1 - μ/μ0 = 1 - (Vs/Vs0)² / (1 - ε)``.

    Eq. (1) written for the shear modulus μ = ρ Vs² instead of the P-wave modulus
    M = ρ V², with the same density raised by the compaction, ρ0 = (1 - ε) ρ*, so that the
    two damages of a state compare (``docs/shear-waves.md``).

    Parameters
    ----------
    vs : float or array
        S velocity at the damaged state (any unit, same as ``vs0``).
    vs0 : float
        S velocity of the initial state.
    strain : float or array
        Macroscopic strain ε* (fraction, compression positive), < 1; 0 leaves out the
        density change.
    """
    return d_macro(vs, vs0, strain)


def d_macro_error(v: Any, v0: float, strain: Any, v_err: Any, v0_err: float = 0.0
                  ) -> np.ndarray | float:
    """One-sigma error of :func:`d_macro` from independent velocity errors.

    ``∂d/∂V = -2V/(V0²(1-ε))``, ``∂d/∂V0 = 2V²/(V0³(1-ε))``.
    """
    v = np.asarray(v, float)
    eps = np.asarray(strain, float)
    g = 1.0 / (1.0 - eps)
    e = np.sqrt((2 * v / v0 ** 2 * g * np.asarray(v_err, float)) ** 2
                + (2 * v ** 2 / v0 ** 3 * g * v0_err) ** 2)
    return float(e) if e.ndim == 0 else e


def damage_ratio(d_macro_values: Any, d_ave_values: Any) -> np.ndarray | float:
    """``d_macro / d_ave``; NaN where ``d_ave == 0`` (the ratio is undefined there)."""
    a = np.asarray(d_macro_values, float)
    b = np.asarray(d_ave_values, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(b != 0, a / np.where(b != 0, b, 1.0), np.nan)
    return float(r) if r.ndim == 0 else r


def d_ave(bond_integrals: Any, sample_area: float) -> float:
    """Average damage: Σ_bonds ∫ d / |D_t| (damage vanishes outside the bonds)."""
    if not sample_area > 0:
        raise ValueError(f"sample_area = {sample_area!r} is invalid; allowed: > 0 (mm²)")
    return float(np.sum(np.asarray(bond_integrals, float)) / sample_area)


def bond_damage_integrals(region: Any, area: Any, d_mean: Any, n_bonds: int,
                          bond_tag0: int = _BOND_TAG0) -> np.ndarray:
    """Per-bond damage integrals ∫_bond d from per-triangle data.

    Parameters
    ----------
    region : int array (n_triangles,)
        FreeFEM region labels; bond j has ``bond_tag0 + j``, beads have smaller labels.
    area : array (n_triangles,)
        Triangle areas, mm².
    d_mean : array (n_triangles,)
        Mean damage on each triangle (for P1dc: the mean of its three values).
    n_bonds : int
        Number of bonds (length of the result; bonds without a triangle get 0).

    Returns
    -------
    ndarray (n_bonds,)
        ∫ d over each bond, mm².
    """
    region = np.asarray(region)
    area = np.asarray(area, float)
    d_mean = np.asarray(d_mean, float)
    if not (region.shape == area.shape == d_mean.shape):
        raise ValueError(f"region {region.shape}, area {area.shape}, d_mean {d_mean.shape}: "
                         "allowed: equal shapes")
    j = region.astype(np.int64) - int(bond_tag0)
    on = (j >= 0)
    if np.any(j[on] >= n_bonds):
        raise ValueError(f"region label {int(region[on].max())} is beyond bond {n_bonds - 1}")
    return np.bincount(j[on], weights=area[on] * d_mean[on], minlength=int(n_bonds))


def bond_angles(centres_a: Any, centres_b: Any) -> np.ndarray:
    """Axis angle of each bond, radians in [0, π): the line joining its beads' centres."""
    a = np.asarray(centres_a, float)
    b = np.asarray(centres_b, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"centres: expected two (n, 2) arrays, got {a.shape} and {b.shape}")
    d = b - a
    return fold_angle(np.arctan2(d[:, 1], d[:, 0]))


def fold_angle(angle: Any) -> np.ndarray:
    """An axis angle modulo π, in [0, π)."""
    return np.mod(np.asarray(angle, float), np.pi)


def bond_class(angle: Any, tol: float = 1e-12) -> np.ndarray:
    """Class of each bond from its angle: ``"x"``, ``"y"`` or ``"other"`` (section 4).

    x-bonds: angle in [-π/6, π/6] modulo π; y-bonds: [π/3, 2π/3] modulo π (closed
    intervals, ``tol`` radians of slack for round-off at the edges).
    """
    a = fold_angle(angle)
    x = (a <= np.pi / 6 + tol) | (a >= 5 * np.pi / 6 - tol)
    y = (a >= np.pi / 3 - tol) & (a <= 2 * np.pi / 3 + tol)
    return np.where(x, "x", np.where(y, "y", "other"))


def class_damage_table(bond_integrals: Any, angles: Any, sample_area: float,
                       bond_areas: Any = None) -> dict:
    """Average damage of each bond class.

    Returns
    -------
    dict
        ``{"x": .., "y": .., "other": .., "total": ..}``: class damage integral divided by
        the sample area (they add up to ``d_ave``); with ``bond_areas`` also
        ``"mean_x"`` etc., the class integral over the class's bond area (mean damage
        inside the class's bonds), and ``"n_x"`` etc., the bond counts.
    """
    integ = np.asarray(bond_integrals, float)
    cls = bond_class(angles)
    if integ.shape != cls.shape:
        raise ValueError(f"{integ.shape[0] if integ.ndim else 0} damage integrals for "
                         f"{cls.shape[0] if cls.ndim else 0} bond angles")
    if not sample_area > 0:
        raise ValueError(f"sample_area = {sample_area!r} is invalid; allowed: > 0 (mm²)")
    out: dict[str, float] = {}
    for c in BOND_CLASSES:
        m = cls == c
        out[c] = float(integ[m].sum() / sample_area)
        out[f"n_{c}"] = int(m.sum())
    out["total"] = float(integ.sum() / sample_area)
    if bond_areas is not None:
        A = np.asarray(bond_areas, float)
        for c in BOND_CLASSES:
            m = cls == c
            s = A[m].sum()
            out[f"mean_{c}"] = float(integ[m].sum() / s) if s > 0 else math.nan
    return out


def class_damage(bond_integrals: Any, angles: Any, sample_area: float) -> tuple[float, float]:
    """``(d_ave^x, d_ave^y)``: damage integrals of the x- and y-bonds over the sample area."""
    t = class_damage_table(bond_integrals, angles, sample_area)
    return t["x"], t["y"]


def damage_angle_histogram(angles: Any, bond_integrals: Any, bins: int = 18,
                           centred: bool = True) -> dict:
    """Damage against bond angle (Figure 15c).

    Parameters
    ----------
    angles : array
        Bond axis angles, radians.
    bond_integrals : array
        ∫ d over each bond.
    bins : int
        Number of angle bins over a period π.
    centred : bool
        Bins on [-π/2, π/2) (x-bonds in the middle) instead of [0, π).

    Returns
    -------
    dict
        ``edges`` (bins+1), ``centres``, ``sum`` (Σ ∫d per bin), ``count`` (bonds per bin),
        ``mean`` (sum/count, NaN for an empty bin), and the per-bond ``angle`` (folded the
        same way) and ``integral`` for a scatter plot.
    """
    if int(bins) < 1:
        raise ValueError(f"bins = {bins} is invalid; allowed: >= 1")
    a = fold_angle(angles)
    if centred:
        a = np.where(a >= np.pi / 2, a - np.pi, a)
        lo = -np.pi / 2
    else:
        lo = 0.0
    integ = np.asarray(bond_integrals, float)
    if integ.shape != a.shape:
        raise ValueError(f"{integ.size} damage integrals for {a.size} angles")
    edges = lo + np.linspace(0.0, np.pi, int(bins) + 1)
    k = np.clip(np.floor((a - lo) / np.pi * bins).astype(int), 0, bins - 1)
    s = np.bincount(k, weights=integ, minlength=bins)
    n = np.bincount(k, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return {"edges": edges, "centres": 0.5 * (edges[1:] + edges[:-1]), "sum": s, "count": n,
            "mean": mean, "angle": a, "integral": integ}
