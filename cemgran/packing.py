"""The cemented packing: polydisperse beads in the cell and the bonds between them.

Construction (:func:`generate_packing`, pure and seeded):

1. Radii are drawn uniformly in ``[r_min, r_max]`` from
   ``numpy.random.default_rng(packing.seed)`` and rescaled by one common factor so
   that the bead area inside the cell is exactly ``packing_fraction · width · height``
   (the rescaled radii may leave the drawn range by that factor, a few %).
2. Positions: a soft-disk quench. Centres start uniformly at random; an overlap
   energy ``Σ (Ri + Rj + g − dij)₊²`` with the skin ``g`` slightly above ``g_min`` is
   minimised with L-BFGS-B, walls entering as bounds on the centres, while the
   radii grow to full size in three steps (0.9, 0.96, 1). The quench from random
   positions is isotropic (no growth direction, no gravity), which the bond fabric
   inherits. When it jams short of zero energy (small, wall-dominated samples),
   radii of random bead pairs are swapped and a swap is kept when it lowers the
   energy: the drawn radius set is unchanged, only who sits where.
3. Walls (documented choice): a bead whose gap to a wall is below
   ``packing.wall_contact_gap`` is moved onto the wall and cut flat by it to the
   depth ``packing.wall_cut``: its centre lies at ``R − wall_cut`` from the wall and
   the chord of half-length ``√(2R·c − c²)`` is a finite flat contact (mesh label of
   the wall). Every other bead keeps at least ``wall_contact_gap`` from the walls,
   so that the void between a bead and a wall is never thinner than what the mesh
   resolves, and such a bead may come to touch the wall during loading (a new
   contact). The bead areas, the packing fraction and the meshes count the cut
   beads without their cut-off segments.
4. Bonds: the ``n_bonds`` pairs with the smallest gaps whose axis is not obstructed
   by a third bead. Bond ``j`` between beads ``a`` and ``b`` is the strip ``|t| < w``
   about the centre-to-centre axis, between the centres, minus both disks:
   ``A = 2 w d − S(Ra, w) − S(Rb, w)`` with ``S(R, w) = w√(R² − w²) + R² asin(w/R)``.
   ``w = λ · min(Ra, Rb)``, capped so that a bond keeps at least ``g_min`` from any
   third bead and from the other bonds on its beads (large λ would make two
   bonds on one bead overlap). λ is calibrated (Brent) so that
   Σ bond area / Σ bead area = ``bond_bead_area_ratio``.

All lengths are mm, areas mm², angles rad.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
from scipy.optimize import brentq, minimize
from scipy.spatial import cKDTree

WALLS = ("bottom", "right", "top", "left")


class PackingError(RuntimeError):
    """The packer could not reach the requested state (too dense, too many bonds)."""


# ----------------------------------------------------------------------------- the data


@dataclass
class Packing:
    """Beads in the cell and the bonds between them.

    Attributes
    ----------
    center : ndarray (N, 2)
        Bead centres, mm.
    radius : ndarray (N,)
        Bead radii, mm.
    cut : ndarray (N, 4) of bool
        Bead ``i`` is cut flat by wall ``k`` (order bottom, right, top, left).
    pair : ndarray (M, 2)
        Bead indices of each bond (``pair[:, 0] < pair[:, 1]``).
    halfwidth : ndarray (M,)
        Half-width ``w`` of each bond strip, mm.
    width, height : float
        Cell size, mm.
    wall_cut : float
        Depth by which wall beads are cut, mm.
    g_min : float
        Minimum gap between beads and minimum feature size, mm.
    lam : float
        Calibrated half-width factor λ (w = λ·min(Ri, Rj) unless capped).
    seed : int
        RNG seed the packing was built from.
    info : dict
        Diagnostics of the construction (iterations, times, caps, ...).
    """

    center: np.ndarray
    radius: np.ndarray
    cut: np.ndarray
    pair: np.ndarray
    halfwidth: np.ndarray
    width: float
    height: float
    wall_cut: float
    g_min: float
    lam: float
    seed: int
    info: dict = field(default_factory=dict)

    @property
    def n_beads(self) -> int:
        return len(self.radius)

    @property
    def n_bonds(self) -> int:
        return len(self.pair)

    @property
    def bead_area(self) -> np.ndarray:
        """Area of each bead inside the cell (disk minus its wall-cut segments), mm²."""
        return bead_areas(self.radius, self.cut, self.wall_cut)

    @property
    def packing_fraction(self) -> float:
        """Σ bead area / (width · height)."""
        return float(self.bead_area.sum() / (self.width * self.height))

    @property
    def distance(self) -> np.ndarray:
        """Centre-to-centre distance of each bond, mm."""
        d = self.center[self.pair[:, 1]] - self.center[self.pair[:, 0]]
        return np.hypot(d[:, 0], d[:, 1])

    @property
    def length(self) -> np.ndarray:
        """Bond length: centre distance minus both radii (the gap on the axis), mm."""
        return self.distance - self.radius[self.pair].sum(axis=1)

    @property
    def angle(self) -> np.ndarray:
        """Angle of the centre-to-centre axis with (Ox), in [0, π)."""
        d = self.center[self.pair[:, 1]] - self.center[self.pair[:, 0]]
        return np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi)

    @property
    def area(self) -> np.ndarray:
        """Analytic area of each bond, mm²."""
        r = self.radius[self.pair]
        return bond_area(r[:, 0], r[:, 1], self.distance, self.halfwidth)

    @property
    def bond_bead_area_ratio(self) -> float:
        """Σ bond area / Σ bead area."""
        return float(self.area.sum() / self.bead_area.sum())

    def gaps(self) -> np.ndarray:
        """Gaps of every bead pair closer than ``2·max(radius)``, mm (for checks)."""
        tree = cKDTree(self.center)
        pairs = tree.query_pairs(2 * self.radius.max() + 1.0, output_type="ndarray")
        if len(pairs) == 0:
            return np.zeros(0)
        d = np.linalg.norm(self.center[pairs[:, 0]] - self.center[pairs[:, 1]], axis=1)
        return d - self.radius[pairs].sum(axis=1)

    def wall_gaps(self) -> np.ndarray:
        """(N, 4) gap of each bead to each wall (negative = cut depth), mm."""
        x, y = self.center[:, 0], self.center[:, 1]
        r = self.radius
        return np.stack([y - r, self.width - x - r, self.height - y - r, x - r], axis=1)


# ----------------------------------------------------------------------------- geometry


def segment_area(radius: np.ndarray | float, depth: float) -> np.ndarray:
    """Area of the circular segment of height ``depth`` cut off a disk of ``radius``."""
    r = np.asarray(radius, dtype=float)
    c = float(depth)
    if c <= 0:
        return np.zeros_like(r)
    return r**2 * np.arccos((r - c) / r) - (r - c) * np.sqrt(2 * r * c - c**2)


def bead_areas(radius: np.ndarray, cut: np.ndarray, depth: float) -> np.ndarray:
    """Disk areas minus the segments cut off by walls (segments never overlap for
    ``depth < R (1 − 1/√2)``, true since ``wall_cut < r_min/2`` … checked by the config)."""
    return np.pi * radius**2 - cut.sum(axis=1) * segment_area(radius, depth)


def strip_disk_area(radius: np.ndarray, w: np.ndarray) -> np.ndarray:
    """S(R, w) = ∫_{−w}^{w} √(R² − t²) dt: half the disk inside the strip ``|t| < w``."""
    return w * np.sqrt(radius**2 - w**2) + radius**2 * np.arcsin(w / radius)


def bond_area(ra: np.ndarray, rb: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Area of the strip ``|t| < w`` between two disk centres at distance ``d``, minus
    both disks: ``2 w d − S(Ra, w) − S(Rb, w)``."""
    return 2 * w * d - strip_disk_area(ra, w) - strip_disk_area(rb, w)


def bond_outline(ca: np.ndarray, cb: np.ndarray, ra: float, rb: float, w: float,
                 n_arc: int = 12) -> np.ndarray:
    """A polygon (K, 2) of the bond between disks (ca, ra) and (cb, rb), CCW.

    Arc on disk a (t from −w to w), side t = +w, arc on disk b, side t = −w.
    """
    d = float(np.hypot(*(cb - ca)))
    e = (cb - ca) / d
    n = np.array([-e[1], e[0]])
    t = np.linspace(-w, w, n_arc)
    sa = np.sqrt(ra**2 - t**2)
    sb = d - np.sqrt(rb**2 - t**2)
    s = np.concatenate([sa, sb[::-1]])
    tt = np.concatenate([t, t[::-1]])
    pts = ca + s[:, None] * e + tt[:, None] * n
    return pts[::-1] if _polygon_area(pts) < 0 else pts


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p (P, 2) to segments a→b (S, 2): (P, S)."""
    ab = b - a
    ap = p[:, None, :] - a[None, :, :]
    tt = np.clip(np.einsum("psk,sk->ps", ap, ab) / np.maximum((ab**2).sum(1), 1e-300), 0, 1)
    proj = a[None] + tt[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - proj, axis=2)


def _polygons_too_close(p: np.ndarray, q: np.ndarray, margin: float) -> bool:
    """Do two polygons intersect or come closer than ``margin``?"""
    pa, pb = p, np.roll(p, -1, axis=0)
    qa, qb = q, np.roll(q, -1, axis=0)
    if _point_segment_distance(p, qa, qb).min() < margin:
        return True
    if _point_segment_distance(q, pa, pb).min() < margin:
        return True
    # Proper edge crossings without a vertex near the other polygon.
    d1 = _cross(pa[:, None], pb[:, None], qa[None])
    d2 = _cross(pa[:, None], pb[:, None], qb[None])
    d3 = _cross(qa[None], qb[None], pa[:, None])
    d4 = _cross(qa[None], qb[None], pb[:, None])
    return bool(np.any((d1 * d2 < 0) & (d3 * d4 < 0)))


def _cross(a, b, c):
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - \
        (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])


# ----------------------------------------------------------------------------- positions


_BLAS_SUFFIXES = ("", "64_")
_BLAS_PREFIXES = ("openblas", "scipy_openblas")


def _loaded_openblas() -> list[tuple[object, object]]:
    """(get, set) thread-count functions of every OpenBLAS loaded in this process."""
    out = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower()
                            and ln.split()[-1].startswith("/")})
    except OSError:
        return out
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre in _BLAS_PREFIXES:
            for suf in _BLAS_SUFFIXES:
                get = getattr(lib, f"{pre}_get_num_threads{suf}", None)
                put = getattr(lib, f"{pre}_set_num_threads{suf}", None)
                if get is not None and put is not None:
                    out.append((get, put))
    return out


@contextlib.contextmanager
def single_thread_blas():
    """Run with one OpenBLAS thread (restored after).

    L-BFGS-B on a few hundred variables makes tiny BLAS calls; on a loaded 2-core
    machine OpenBLAS's thread hand-off made each iteration ~1 ms instead of ~50 µs
    (a 10-20× slower packer).
    """
    libs = _loaded_openblas()
    saved = []
    for get, put in libs:
        try:
            saved.append((put, int(get())))
            put(1)
        except Exception:  # noqa: BLE001, S112 - a foreign symbol: leave it alone
            continue
    try:
        yield
    finally:
        for put, n in saved:
            with contextlib.suppress(Exception):
                put(n)


def _overlap_energy(x: np.ndarray, radius: np.ndarray, skin: float, cutoff: float):
    """E = Σ (Ri + Rj + skin − dij)₊² and its gradient, for flat positions x."""
    p = x.reshape(-1, 2)
    pairs = cKDTree(p).query_pairs(cutoff, output_type="ndarray")
    grad = np.zeros_like(p)
    if len(pairs) == 0:
        return 0.0, grad.ravel()
    i, j = pairs[:, 0], pairs[:, 1]
    dv = p[j] - p[i]
    d = np.sqrt((dv**2).sum(1))
    ov = radius[i] + radius[j] + skin - d
    m = ov > 0
    if not np.any(m):
        return 0.0, grad.ravel()
    i, j, dv, d, ov = i[m], j[m], dv[m], d[m], ov[m]
    e = float(np.sum(ov**2))
    # dE/dpj = −2 ov (pj − pi)/d ; dE/dpi = +2 ov (pj − pi)/d
    g = (2 * ov / np.maximum(d, 1e-12))[:, None] * dv
    np.add.at(grad, i, g)
    np.add.at(grad, j, -g)
    return e, grad.ravel()


def _bounds(radius: np.ndarray, width: float, height: float, lo: np.ndarray,
            hi: np.ndarray, cut: np.ndarray | None = None) -> list[tuple[float, float]]:
    """L-BFGS-B bounds from per-bead wall offsets lo/hi (N, 4): centre ∈ [R+lo, L−R−hi].

    A bead cut by a wall has its normal coordinate pinned at ``R + lo`` from that wall.
    """
    b = []
    for k in range(len(radius)):
        r = radius[k]
        bx = [r + lo[k, 3], width - r - hi[k, 1]]   # x: left, right
        by = [r + lo[k, 0], height - r - hi[k, 2]]  # y: bottom, top
        if cut is not None:
            if cut[k, 3]:
                bx[1] = bx[0]
            elif cut[k, 1]:
                bx[0] = bx[1]
            if cut[k, 0]:
                by[1] = by[0]
            elif cut[k, 2]:
                by[0] = by[1]
        b.append(tuple(bx))
        b.append(tuple(by))
    return b


def _relax(x0: np.ndarray, radius: np.ndarray, skin: float, bounds, maxiter: int = 20000
           ) -> tuple[np.ndarray, float, int]:
    """Minimise the overlap energy from x0 (N, 2) within bounds; return x, E, iterations.

    The energy is scaled by 1/skin² inside the optimiser, so that its stopping
    tolerances are relative to the skin; an unjammed state ends at E = 0 exactly.
    """
    cutoff = 2 * radius.max() + skin
    scale = 1.0 / skin**2

    def fun(x):
        e, g = _overlap_energy(x, radius, skin, cutoff)
        return e * scale, g * scale

    res = minimize(fun, x0.ravel(), jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": maxiter, "maxcor": 20, "ftol": 1e-14, "gtol": 1e-10,
                            "maxfun": 4 * maxiter})
    return res.x.reshape(-1, 2), float(res.fun) / scale, int(res.nit)


def _wall_lo_hi(cut: np.ndarray, depth: float, contact_gap: float | None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per-bead bound offsets: −depth on walls it is cut by (pinned), else +contact_gap
    (or −depth for every wall during the first quench, ``contact_gap=None``)."""
    if contact_gap is None:
        off = np.full(cut.shape, -depth)
        return off, off
    off = np.where(cut, -depth, contact_gap)
    return off, off


def _fraction_scale(radius: np.ndarray, cut: np.ndarray, depth: float, target: float
                    ) -> float:
    """The factor s such that the cut bead areas of s·radius sum to ``target``."""
    def f(s):
        return bead_areas(s * radius, cut, depth).sum() - target
    return brentq(f, 0.5, 2.0, xtol=1e-15, rtol=1e-15)


def _overlapping_beads(x: np.ndarray, r: np.ndarray, skin: float) -> np.ndarray:
    """Indices of the beads overlapping a neighbour (within the skin)."""
    pairs = cKDTree(x).query_pairs(2 * r.max() + skin, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, dtype=np.int64)
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    ov = r[pairs].sum(1) + skin - d > 1e-6 * skin
    return np.unique(pairs[ov])


def _relax_swapping(rng: np.random.Generator, x: np.ndarray, r: np.ndarray, skin: float,
                    bounds_of, prepare, max_swaps: int) -> tuple[np.ndarray, np.ndarray,
                                                                float, int]:
    """Relax; while overlaps remain, try swapping the radii of two random beads
    (keeping the drawn radius set) and keep a swap when it lowers the energy.

    Swap moves are what lets a small, wall-dominated sample reach a dense state
    that a plain quench jams short of. Returns x, r, energy, number of swaps tried.
    """
    b = bounds_of(r)
    x, e, _ = _relax(prepare(_clip(x, b), r), r, skin, b)
    tries = 0
    tol = (1e-3 * skin) ** 2
    while e > tol and tries < max_swaps:
        tries += 1
        # Swap a bead caught in an overlap with a smaller bead anywhere: a random pair
        # would rarely touch the jammed spot of a large sample.
        jammed = _overlapping_beads(x, r, skin)
        i = int(rng.choice(jammed)) if len(jammed) else int(rng.integers(len(r)))
        smaller = np.flatnonzero(r < r[i])
        if len(smaller) == 0:
            continue
        j = int(rng.choice(smaller))
        r2 = r.copy()
        r2[[i, j]] = r2[[j, i]]
        b2 = bounds_of(r2)
        # A short relax tells a promising swap; jammed states are not polished.
        x2, e2, _ = _relax(prepare(_clip(x, b2), r2), r2, skin, b2, maxiter=300)
        if e2 < e:
            x, r, e = x2, r2, e2
    return x, r, e, tries


def place_beads(rng: np.random.Generator, radius: np.ndarray, width: float, height: float,
                skin: float, depth: float, contact_gap: float, target_area: float,
                max_swaps: int | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Quench random centres to a non-overlapping state; cut the wall beads.

    ``max_swaps`` bounds the radius-swap trials (default ``40000 / N`` within
    [100, 1000], so that an unreachable fraction fails within ~30 s at paper scale).
    Returns centres (N, 2), final radii (rescaled to ``target_area``), cut (N, 4), info.
    """
    n = len(radius)
    if max_swaps is None:
        max_swaps = max(100, min(1000, 40000 // max(n, 1)))
    info: dict = {"swaps": 0}
    t0 = time.perf_counter()
    no_cut = np.zeros((n, 4), dtype=bool)
    lo, hi = _wall_lo_hi(no_cut, depth, None)
    x = np.column_stack([rng.uniform(0, width, n), rng.uniform(0, height, n)])
    r = radius
    # Grow to full size in a few stages; each starts nearly overlap-free, so the
    # quench stays easy close to jamming.
    energy = np.inf
    for grow in (0.9, 0.96, 1.0):
        rg = r * grow
        b = _bounds(rg, width, height, lo, hi)
        x, energy, _ = _relax(_clip(x, b), rg, skin, b)
    if energy > (1e-3 * skin) ** 2:
        x, r, energy, tries = _relax_swapping(
            rng, x, r, skin, lambda rr: _bounds(rr, width, height, lo, hi),
            lambda xx, rr: xx, max_swaps)
        info["swaps"] += tries
    info["quench_energy"] = energy
    if energy > (1e-3 * skin) ** 2:
        raise PackingError(
            f"packing: could not separate {n} beads at this packing fraction "
            f"(residual overlap energy {energy:.3g} mm²); lower packing.packing_fraction "
            "or packing.g_min")
    # Walls: beads closer than contact_gap are put onto the wall and cut by it; the
    # radii are rescaled so that the cut areas hit the fraction exactly.
    cut = _near_walls(x, r, width, height, contact_gap)
    for _it in range(8):
        s = _fraction_scale(r, cut, depth, target_area)
        r = r * s
        lo, hi = _wall_lo_hi(cut, depth, contact_gap)
        x, r, energy, tries = _relax_swapping(
            rng, x, r, skin, lambda rr, lo=lo, hi=hi: _bounds(rr, width, height, lo, hi, cut),
            lambda xx, rr: _pin(xx, rr, width, height, cut, depth), max_swaps)
        info["swaps"] += tries
        x = _pin(x, r, width, height, cut, depth)
        if energy <= (1e-3 * skin) ** 2 and abs(s - 1) < 1e-12:
            break
    else:
        raise PackingError("packing: wall contacts did not settle; lower "
                           "packing.packing_fraction or change packing.seed")
    if energy > (1e-3 * skin) ** 2:
        raise PackingError(f"packing: residual overlap {energy:.3g} mm² after cutting "
                           "the wall beads; lower packing.packing_fraction")
    info["place_time_s"] = round(time.perf_counter() - t0, 3)
    return x, r, cut, info


def _clip(x: np.ndarray, b) -> np.ndarray:
    lo = np.array(b, dtype=float).reshape(-1, 2, 2)[:, :, 0]
    hi = np.array(b, dtype=float).reshape(-1, 2, 2)[:, :, 1]
    return np.clip(x, lo, hi)


def _pin(x: np.ndarray, r: np.ndarray, width: float, height: float, cut: np.ndarray,
         depth: float) -> np.ndarray:
    """Put the centres of cut beads exactly at ``R − depth`` from their walls."""
    x = x.copy()
    x[cut[:, 0], 1] = r[cut[:, 0]] - depth
    x[cut[:, 1], 0] = width - r[cut[:, 1]] + depth
    x[cut[:, 2], 1] = height - r[cut[:, 2]] + depth
    x[cut[:, 3], 0] = r[cut[:, 3]] - depth
    return x


def _near_walls(x, r, width, height, contact_gap, strict=False) -> np.ndarray:
    gaps = np.stack([x[:, 1] - r, width - x[:, 0] - r, height - x[:, 1] - r, x[:, 0] - r], 1)
    # strict: a bound-held bead sits at exactly contact_gap; only a violation counts.
    tol = -1e-9 if strict else 0.0
    return gaps < contact_gap + tol


# ----------------------------------------------------------------------------- bonds


def candidate_pairs(center: np.ndarray, radius: np.ndarray, g_min: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Bead pairs sorted by gap whose axis between the two surfaces is clear of
    every third bead by at least ``g_min``. Returns pairs (P, 2) and gaps (P,)."""
    tree = cKDTree(center)
    rmax = radius.max()
    pairs = tree.query_pairs(2 * rmax + 2 * rmax, output_type="ndarray")
    dv = center[pairs[:, 1]] - center[pairs[:, 0]]
    d = np.hypot(dv[:, 0], dv[:, 1])
    gap = d - radius[pairs].sum(1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0], gap))
    pairs, gap, d, dv = pairs[order], gap[order], d[order], dv[order]
    keep = np.ones(len(pairs), dtype=bool)
    for k, (a, b) in enumerate(pairs):
        # The axis segment between the two surfaces.
        e = dv[k] / d[k]
        pa = center[a] + radius[a] * e
        pb = center[b] - radius[b] * e
        mid = 0.5 * (pa + pb)
        near = tree.query_ball_point(mid, 0.5 * gap[k] + rmax + g_min)
        for m in near:
            if m in (a, b):
                continue
            dist = _point_segment_distance(center[m][None], pa[None], pb[None])[0, 0]
            if dist < radius[m] + g_min:
                keep[k] = False
                break
    return pairs[keep], gap[keep]


def _third_bead_caps(center, radius, pair, wmax, g_min) -> np.ndarray:
    """Largest half-width (≤ wmax) keeping each bond ≥ g_min from every third bead."""
    tree = cKDTree(center)
    caps = wmax.copy()
    for k, (a, b) in enumerate(pair):
        mid = 0.5 * (center[a] + center[b])
        reach = 0.5 * np.hypot(*(center[b] - center[a])) + wmax[k] + radius.max() + g_min
        others = [m for m in tree.query_ball_point(mid, reach) if m not in (a, b)]
        if not others:
            continue

        def clear(w, k=k, a=a, b=b, others=others):
            poly = bond_outline(center[a], center[b], radius[a], radius[b], w)
            pa, pb = poly, np.roll(poly, -1, axis=0)
            dist = _point_segment_distance(center[others], pa, pb).min(axis=1)
            return np.all(dist >= radius[others] + g_min)

        if clear(wmax[k]):
            continue
        lo, hi = 0.0, wmax[k]
        for _ in range(24):
            mid_w = 0.5 * (lo + hi)
            lo, hi = (mid_w, hi) if clear(mid_w) else (lo, mid_w)
        caps[k] = lo
    return caps


def _shared_bead_conflicts(radius, pair, center) -> tuple[np.ndarray, ...]:
    """Every pair of bonds (k, m) on a common bead i with their angular distance α."""
    dv = center[pair[:, 1]] - center[pair[:, 0]]
    ang = np.arctan2(dv[:, 1], dv[:, 0])
    ends = np.concatenate([pair[:, 0], pair[:, 1]])
    bond = np.concatenate([np.arange(len(pair)), np.arange(len(pair))])
    direction = np.concatenate([ang, ang + np.pi])
    order = np.argsort(ends, kind="stable")
    ends, bond, direction = ends[order], bond[order], direction[order]
    ks, ms, alphas, beads = [], [], [], []
    starts = np.searchsorted(ends, np.arange(len(radius)))
    stops = np.searchsorted(ends, np.arange(len(radius)), side="right")
    for i in range(len(radius)):
        idx = np.arange(starts[i], stops[i])
        if len(idx) < 2:
            continue
        p, q = np.triu_indices(len(idx), 1)
        ks.append(bond[idx[p]])
        ms.append(bond[idx[q]])
        diff = direction[idx[p]] - direction[idx[q]]
        alphas.append(np.abs((diff + np.pi) % (2 * np.pi) - np.pi))
        beads.append(np.full(len(p), i))
    if not ks:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0), e
    return (np.concatenate(ks), np.concatenate(ms), np.concatenate(alphas),
            np.concatenate(beads))


def _resolve_shared_bead(radius, w, conflicts, g_min, passes: int = 100) -> np.ndarray:
    """Shrink half-widths so that bonds on one bead are separated on its surface.

    Bonds k, m on bead i at angular distance α (axis directions seen from i) need
    asin(wk/Ri) + asin(wm/Ri) + g_min/Ri ≤ α. Each violated constraint asks both
    angles to shrink by the factor that fits it exactly; a bond takes the smallest
    factor asked of it; repeated until no conflict remains (widths only decrease).
    """
    k, m, alpha, bead = conflicts
    w = w.copy()
    if len(k) == 0:
        return w
    ri = radius[bead]
    room = np.maximum(alpha - g_min / ri, 0.0)
    for _ in range(passes):
        bk = np.arcsin(np.minimum(w[k] / ri, 1.0))
        bm = np.arcsin(np.minimum(w[m] / ri, 1.0))
        over = bk + bm > room * (1 + 1e-12) + 1e-15
        if not np.any(over):
            return w
        f = np.ones(len(w))
        fac = room[over] / (bk[over] + bm[over])
        np.minimum.at(f, k[over], fac)
        np.minimum.at(f, m[over], fac)
        # Convert the angle factor to a width factor on the bead that constrains it:
        # w' = Ri sin(f asin(w/Ri)); use the most constraining of the bond's beads.
        new_w = w.copy()
        for idx, b_of in ((k[over], bead[over]), (m[over], bead[over])):
            beta = np.arcsin(np.minimum(w[idx] / radius[b_of], 1.0))
            cand = radius[b_of] * np.sin(beta * f[idx])
            np.minimum.at(new_w, idx, cand)
        w = new_w
    return w


def bond_halfwidths(radius, pair, lam: float, caps: np.ndarray, conflicts, g_min: float
                    ) -> np.ndarray:
    """Half-widths w = min(λ·min(Ri, Rj), cap), then separated on shared beads."""
    w = np.minimum(lam * radius[pair].min(axis=1), caps)
    return _resolve_shared_bead(radius, w, conflicts, g_min)


def _segment_distance(a0, a1, b0, b1) -> np.ndarray:
    """Distance between segment a0-a1 (2,) and segments b0-b1 (S, 2); 0 if crossing."""
    d = np.minimum.reduce([
        _point_segment_distance(a0[None], b0, b1)[0],
        _point_segment_distance(a1[None], b0, b1)[0],
        _point_segment_distance(b0, a0[None], a1[None])[:, 0],
        _point_segment_distance(b1, a0[None], a1[None])[:, 0]])
    c1 = _cross(a0, a1, b0)
    c2 = _cross(a0, a1, b1)
    c3 = _cross(b0, b1, a0[None])
    c4 = _cross(b0, b1, a1[None])
    return np.where((c1 * c2 < 0) & (c3 * c4 < 0), 0.0, d)


def select_pairs(center, radius, n_bonds: int, g_min: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``n_bonds`` unobstructed pairs of smallest gap whose bond axes do not
    cross (nor come within ``g_min`` of) an already chosen bond's axis."""
    pairs, gaps = candidate_pairs(center, radius, g_min)
    e = center[pairs[:, 1]] - center[pairs[:, 0]]
    e /= np.linalg.norm(e, axis=1)[:, None]
    p0 = center[pairs[:, 0]] + radius[pairs[:, 0], None] * e
    p1 = center[pairs[:, 1]] - radius[pairs[:, 1], None] * e
    chosen: list[int] = []
    for k in range(len(pairs)):
        if len(chosen) == n_bonds:
            break
        if chosen:
            c = np.asarray(chosen)
            share = np.isin(pairs[c], pairs[k]).any(axis=1)
            c = c[~share]
            if len(c) and _segment_distance(p0[k], p1[k], p0[c], p1[c]).min() < g_min:
                continue
        chosen.append(k)
    if len(chosen) < n_bonds:
        raise PackingError(
            f"packing.n_bonds = {n_bonds} is more than this packing can hold: only "
            f"{len(chosen)} bead pairs can be bonded without a bond crossing a bead or "
            f"another bond (try packing.n_bonds <= {len(chosen)})")
    idx = np.asarray(chosen)
    return np.sort(pairs[idx], axis=1), gaps[idx]


def make_bonds(center: np.ndarray, radius: np.ndarray, cut: np.ndarray, bead_area_total: float,
               n_bonds: int, ratio: float, g_min: float, lam_max: float = 0.7
               ) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """Choose the bonded pairs and calibrate λ to the bond/bead area ratio.

    ``lam_max`` bounds λ (w ≤ 0.7·min R keeps a bond's edge angle ≤ 44° on its beads).

    Returns pair (M, 2), halfwidth (M,), λ, info.
    """
    t0 = time.perf_counter()
    pair, gaps = select_pairs(center, radius, n_bonds, g_min)
    rmin = radius[pair].min(axis=1)
    caps = _third_bead_caps(center, radius, pair, lam_max * rmin, g_min)
    conflicts = _shared_bead_conflicts(radius, pair, center)
    d = np.hypot(*(center[pair[:, 1]] - center[pair[:, 0]]).T)
    ra, rb = radius[pair[:, 0]], radius[pair[:, 1]]
    target = ratio * bead_area_total

    def total(lam):
        w = bond_halfwidths(radius, pair, lam, caps, conflicts, g_min)
        return bond_area(ra, rb, d, w).sum()

    n_fix = 0
    for _attempt in range(20):
        if total(lam_max) < target:
            raise PackingError(
                f"packing.bond_bead_area_ratio = {ratio}: the {n_bonds} bonds reach at most "
                f"{total(lam_max) / bead_area_total:.4f} (half-width {lam_max}·min R)")
        lam = brentq(lambda v: total(v) - target, 1e-6, lam_max, xtol=1e-14, rtol=1e-14)
        w = bond_halfwidths(radius, pair, lam, caps, conflicts, g_min)
        # Bonds that do not share a bead may still come too close: cap both, recalibrate.
        tmp = Packing(center=center, radius=radius, cut=cut, pair=pair, halfwidth=w,
                      width=0.0, height=0.0, wall_cut=0.0, g_min=g_min, lam=lam, seed=0)
        bad = [(k, m) for k, m in bond_overlaps(tmp, g_min)
               if not np.isin(pair[k], pair[m]).any()]
        if not bad:
            break
        for k, m in bad:
            caps[k] = min(caps[k], 0.8 * w[k])
            caps[m] = min(caps[m], 0.8 * w[m])
        n_fix += len(bad)
    else:
        raise PackingError("packing: could not separate neighbouring bonds; lower "
                           "packing.bond_bead_area_ratio or packing.n_bonds")
    info = {"gap_threshold_mm": float(gaps.max()),
            "bonds_capped": int(np.sum(caps < lam * rmin * (1 - 1e-9))),
            "bonds_narrowed": int(np.sum(w < lam * rmin * (1 - 1e-9))),
            "neighbour_bond_fixes": n_fix,
            "bond_time_s": round(time.perf_counter() - t0, 3)}
    return pair, w, float(lam), info


def bond_overlaps(pk: Packing, margin: float | None = None) -> list[tuple[int, int]]:
    """Pairs of bonds whose outlines intersect or come closer than ``margin``
    (default ``0``) — a check; :func:`generate_packing` guarantees none share a bead."""
    margin = 0.0 if margin is None else margin
    polys = [bond_outline(pk.center[a], pk.center[b], pk.radius[a], pk.radius[b], w)
             for (a, b), w in zip(pk.pair, pk.halfwidth)]
    cent = np.array([p.mean(0) for p in polys])
    ext = np.array([np.linalg.norm(p - c, axis=1).max() for p, c in zip(polys, cent)])
    tree = cKDTree(cent)
    out = []
    for k, m in tree.query_pairs(2 * ext.max() + margin):
        if np.hypot(*(cent[k] - cent[m])) > ext[k] + ext[m] + margin:
            continue
        if _polygons_too_close(polys[k], polys[m], margin):
            out.append((int(k), int(m)))
    return out


# ----------------------------------------------------------------------------- the packer


def generate_packing(cfg) -> Packing:
    """Build the seeded packing and its bonds from ``cfg`` (a :class:`RunConfig`).

    Pure: the same configuration gives identical arrays. Raises
    :class:`~cemgran.config.ConfigError` for invalid inputs and :class:`PackingError`
    when the requested state cannot be built.
    """
    from .config import ConfigError, validate

    validate(cfg)
    p, c = cfg.packing, cfg.cell
    if p.kind != "disks":
        raise ConfigError("packing.kind", p.kind, '"disks" (a block has no packing)')
    t0 = time.perf_counter()
    rng = np.random.default_rng(p.seed)
    radius = rng.uniform(p.r_min, p.r_max, p.n_beads)
    target = p.packing_fraction * c.width * c.height
    radius *= math.sqrt(target / np.sum(np.pi * radius**2))
    # The skin keeps gaps a hair above g_min after the quench's final tolerance.
    skin = p.g_min * (1 + 1e-3) + 1e-6
    try:
        with single_thread_blas():
            center, radius, cut, info = place_beads(rng, radius, c.width, c.height, skin,
                                                    p.wall_cut, p.wall_contact_gap, target)
    except PackingError as exc:
        raise PackingError(f"packing.packing_fraction = {p.packing_fraction} with "
                           f"packing.g_min = {p.g_min} mm, {p.n_beads} beads in "
                           f"{c.width} × {c.height} mm: {exc}") from None
    pk_area = bead_areas(radius, cut, p.wall_cut).sum()
    pair, w, lam, binfo = make_bonds(center, radius, cut, pk_area, p.n_bonds,
                                     p.bond_bead_area_ratio, p.g_min)
    info.update(binfo)
    info["total_time_s"] = round(time.perf_counter() - t0, 3)
    pk = Packing(center=center, radius=radius, cut=cut, pair=pair, halfwidth=w,
                 width=c.width, height=c.height, wall_cut=p.wall_cut, g_min=p.g_min,
                 lam=lam, seed=p.seed, info=info)
    gaps = pk.gaps()
    if gaps.min() < p.g_min * (1 - 1e-9):
        raise PackingError(f"packing: a gap of {gaps.min():.3g} mm < packing.g_min")
    return pk


# ----------------------------------------------------------------------------- statistics


def fabric_statistics(pk: Packing, n_angle_bins: int = 36, n_length_bins: int = 20) -> dict:
    """The numbers of Figure 2 and isotropy measures of the bond fabric.

    Returns
    -------
    dict
        ``angle`` and ``length`` per bond (panel a); ``polar_edges`` / ``polar_density``
        over [0, 2π) counting each bond at θ and θ + π (panel b, a probability
        density in 1/rad); ``length_edges`` / ``length_density`` (panel c, 1/mm);
        the fabric tensor ``F = ⟨n ⊗ n⟩`` and its anisotropy ``2 (λ1 − λ2)/(λ1 + λ2)``
        (0 for an isotropic fabric; its rms is 2/√M for M random directions), its
        principal direction, the correlation between length and cos 2θ, and
        summary numbers (count, fraction, ratio, gaps below 0.05 mm, wall beads).
    """
    th = pk.angle
    ln = pk.length
    both = np.concatenate([th, th + np.pi])
    pe = np.linspace(0, 2 * np.pi, n_angle_bins + 1)
    pd, _ = np.histogram(both, bins=pe, density=True)
    le = np.linspace(0, max(float(ln.max()), 1e-9) * 1.0001, n_length_bins + 1)
    ld, _ = np.histogram(ln, bins=le, density=True)
    n = np.column_stack([np.cos(th), np.sin(th)])
    F = n.T @ n / len(n)
    ev, evec = np.linalg.eigh(F)
    aniso = float(2 * (ev[1] - ev[0]) / (ev[1] + ev[0]))
    c2 = np.cos(2 * th)
    corr = float(np.corrcoef(ln, c2)[0, 1]) if np.std(ln) > 0 else 0.0
    coord = np.bincount(pk.pair.ravel(), minlength=pk.n_beads)
    return {
        "n_beads": pk.n_beads, "n_bonds": pk.n_bonds,
        "packing_fraction": pk.packing_fraction,
        "bond_bead_area_ratio": pk.bond_bead_area_ratio,
        "bond_total_area_ratio": float(pk.area.sum() / (pk.width * pk.height)),
        "lambda": pk.lam,
        "radius_min_mm": float(pk.radius.min()), "radius_max_mm": float(pk.radius.max()),
        "angle": th, "length": ln,
        "polar_edges": pe, "polar_density": pd,
        "length_edges": le, "length_density": ld,
        "fabric_tensor": F, "fabric_anisotropy": aniso,
        "fabric_direction_rad": float(np.mod(np.arctan2(evec[1, 1], evec[0, 1]), np.pi)),
        "length_cos2theta_correlation": corr,
        "length_min_mm": float(ln.min()), "length_median_mm": float(np.median(ln)),
        "length_max_mm": float(ln.max()),
        "bonds_length_below_0.05mm": int(np.sum(ln < 0.05)),
        "min_gap_mm": float(pk.gaps().min()),
        "mean_coordination": float(coord.mean()),
        "beads_without_bond": int(np.sum(coord == 0)),
        "beads_on_wall": {w: int(pk.cut[:, k].sum()) for k, w in enumerate(WALLS)},
    }


def summary_line(stats: dict) -> str:
    """A one-line human summary of :func:`fabric_statistics`."""
    w = stats["beads_on_wall"]
    return (f"pack: {stats['n_beads']} beads, fraction {stats['packing_fraction']:.4f}, "
            f"{stats['n_bonds']} bonds (λ = {stats['lambda']:.3f}), bond/bead area "
            f"{100 * stats['bond_bead_area_ratio']:.2f} %, {stats['bonds_length_below_0.05mm']}"
            f" bonds shorter than 0.05 mm, min gap {1e3 * stats['min_gap_mm']:.1f} µm, "
            f"fabric anisotropy {stats['fabric_anisotropy']:.3f}, wall beads "
            f"b/r/t/l {w['bottom']}/{w['right']}/{w['top']}/{w['left']}")


# ----------------------------------------------------------------------------- files


def write_packing(pk: Packing, path: str | Path, cfg) -> Path:
    """Write ``packing.h5`` (atomic, with provenance).

    Layout: ``beads/center`` (N, 2) mm, ``beads/radius`` (N,) mm, ``beads/area`` (N,)
    mm², ``beads/cut`` (N, 4) bool (bottom, right, top, left); ``bonds/pair`` (M, 2),
    ``bonds/area`` mm², ``bonds/angle`` rad in [0, π), ``bonds/length`` mm,
    ``bonds/halfwidth`` mm; ``stats/...`` (the Figure 2 numbers, with units in
    attributes); root attributes ``width``, ``height``, ``packing_fraction``, ``seed``,
    ``wall_cut``, ``g_min``, ``lambda``, ``bond_bead_area_ratio`` and the provenance.
    """
    from .store import atomic_h5, provenance

    stats = fabric_statistics(pk)
    path = Path(path)
    with atomic_h5(path, provenance(cfg)) as f:
        f.attrs.update({"width": pk.width, "height": pk.height,
                        "packing_fraction": pk.packing_fraction, "seed": pk.seed,
                        "wall_cut": pk.wall_cut, "g_min": pk.g_min, "lambda": pk.lam,
                        "bond_bead_area_ratio": pk.bond_bead_area_ratio,
                        "units": "mm, mm², rad", "walls_order": ",".join(WALLS),
                        "info_json": json.dumps(pk.info, default=str)})
        g = f.create_group("beads")
        g["center"] = pk.center
        g["radius"] = pk.radius
        g["area"] = pk.bead_area
        g["cut"] = pk.cut
        g = f.create_group("bonds")
        g["pair"] = pk.pair.astype(np.int64)
        g["area"] = pk.area
        g["angle"] = pk.angle
        g["length"] = pk.length
        g["halfwidth"] = pk.halfwidth
        s = f.create_group("stats")
        for key in ("polar_edges", "polar_density", "length_edges", "length_density",
                    "fabric_tensor"):
            s[key] = stats[key]
        s.attrs.update({k: v for k, v in stats.items()
                        if isinstance(v, (int, float)) and not isinstance(v, bool)})
        s.attrs["beads_on_wall_json"] = json.dumps(stats["beads_on_wall"])
        s.attrs["units"] = ("polar_density 1/rad over [0, 2π) counting θ and θ+π; "
                            "length_density 1/mm; lengths mm")
    return path


def read_packing(path: str | Path) -> Packing:
    """Read a ``packing.h5`` written by :func:`write_packing`."""
    with h5py.File(path, "r") as f:
        a = f.attrs
        return Packing(center=f["beads/center"][...], radius=f["beads/radius"][...],
                       cut=f["beads/cut"][...].astype(bool),
                       pair=f["bonds/pair"][...].astype(np.int64),
                       halfwidth=f["bonds/halfwidth"][...],
                       width=float(a["width"]), height=float(a["height"]),
                       wall_cut=float(a["wall_cut"]), g_min=float(a["g_min"]),
                       lam=float(a["lambda"]), seed=int(a["seed"]),
                       info=json.loads(a.get("info_json", "{}")))


def pack_stage(cfg, out_dir: str | Path) -> Path:
    """Generate the packing, write ``DIR/packing.h5`` and ``DIR/figures/fig2_packing.png``
    (and ``.pdf``), print a one-line summary; return the path of ``packing.h5``."""
    out_dir = Path(out_dir)
    pk = generate_packing(cfg)
    path = write_packing(pk, out_dir / "packing.h5", cfg)
    stats = fabric_statistics(pk)
    from .figures.packing import plot_packing_stats

    plot_packing_stats(pk, out_dir / "figures" / "fig2_packing.png", stats=stats)
    print(summary_line(stats) + f" ({pk.info['total_time_s']:.1f} s) → {path}")
    return path
