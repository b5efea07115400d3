"""The cemented packing: polydisperse beads in the cell and the bonds between them.

Construction (:func:`generate_packing`, pure and seeded):

1. Radii are drawn uniformly in ``[r_min, r_max]`` from
   ``numpy.random.default_rng(packing.seed)`` and rescaled by one common factor so
   that the bead area inside the cell is exactly ``packing_fraction · width · height``
   (the rescaled radii may leave the drawn range by that factor, a few %).
2. Gaps: every bead pair has its own target gap, drawn uniformly in
   ``[packing.g_min, packing.g_max]`` from a hash of the seed and the two indices
   (:class:`GapLaw`): the cement film between two grains varies from contact to
   contact, and the paper's bond lengths have "no minimal limit" (§2.2). A jammed
   contact ends at its own target, so the bond lengths inherit a continuous law with no
   peak (a single jamming skin put two thirds of the bonds at one length).
3. Positions: a soft-disk quench. Centres start uniformly at random; the overlap
   energy ``Σ (Ri + Rj + g_ij − dij)₊²`` is minimised with L-BFGS-B, walls entering as
   bounds on the centres, while the radii grow to full size in three steps (0.9, 0.96,
   1). The quench from random positions is isotropic (no growth direction, no gravity),
   which the bond fabric inherits. When it jams short of zero energy, radii of random
   bead pairs are swapped and a swap is kept when it lowers the energy (the drawn radius
   set is unchanged); a jam whose every gap is still at least ``g_min`` is accepted.
4. Walls (documented choice): a share ``packing.wall_contact_fraction`` of the beads may
   touch each wall (drawn per bead and wall); those of them closer than
   ``packing.wall_contact_gap`` after the first quench are moved onto the wall and cut
   flat by it to the depth ``packing.wall_cut`` (centre at ``R − wall_cut``, a chord of
   half-length ``√(2R·c − c²)``: the wall label of the mesh). Every other bead keeps
   its own target gap to each wall, drawn uniformly in ``[g_min, wall_contact_gap]``,
   so that the beads nearest a wall sit at gaps down to ``g_min`` and new bead–wall
   contacts come in early in a compression (§3.3). A wall with no contact takes its
   nearest bead. The bead areas, the fraction and the meshes count the cut beads
   without their cut-off segments.
5. Bonds: the ``n_bonds`` pairs with the smallest gaps whose axis is not obstructed by
   a third bead. Each bond is a pendular bridge (:func:`meniscus`): its free surfaces
   are circular arcs of radius ρ cutting both beads at the cement contact angle
   ``packing.bond_contact_angle``, so it joins its beads without corners that stand out
   of the neck. Its area, the cement it holds, is ``τ · share`` with the share of the
   Dvorkin et al. (1994) contact-cement scheme (:func:`cement_shares`): a uniform coat
   τ on the grains gathered at their contacts. ρ is capped so that a bond's contact
   arcs stay within 44° on a bead, it keeps ``packing.bond_clearance`` from third beads
   and from the other bonds, and bonds on one bead stay apart on its surface; τ is
   calibrated (Brent) so that Σ bond area / Σ bead area = ``bond_bead_area_ratio``.

All lengths are mm, areas mm², angles rad (``packing.bond_contact_angle``: degrees).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
from scipy.optimize import brentq, minimize
from scipy.spatial import cKDTree

LOGGER = logging.getLogger(__name__)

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
        Half-width ``w = R sin ψ`` of each bond's contact line on its smaller bead, mm.
    width, height : float
        Cell size, mm.
    wall_cut : float
        Depth by which wall beads are cut, mm.
    g_min : float
        Lower end of the law the bead-pair target gaps are drawn from, mm.
    lam : float
        Calibrated cement coat thickness τ (mm) that sets each bond's cement area.
    seed : int
        RNG seed the packing was built from.
    info : dict
        Diagnostics of the construction (iterations, times, caps, ...).
    contact_angle : float
        Cement contact angle θ of every bond's free surface on its beads, rad.
    rho : ndarray (M,), optional
        Meniscus radius of each bond, mm; derived from ``halfwidth`` when omitted.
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
    contact_angle: float = math.radians(30.0)
    rho: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.rho is None and len(self.pair):
            r = self.radius[self.pair]
            self.rho = rho_from_halfwidth(r[:, 0], r[:, 1], self.distance, self.halfwidth,
                                          self.contact_angle)
        elif self.rho is None:
            self.rho = np.zeros(0)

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
        return bond_area(r[:, 0], r[:, 1], self.distance, self.rho, self.contact_angle)

    def bond_geometry(self) -> dict:
        """Each bond's pendular shape in cell coordinates.

        Returns
        -------
        dict
            ``psi`` (M, 2): half-angles of the contact arcs on beads ``pair[:, 0]`` and
            ``pair[:, 1]``, rad; ``phi`` (M,): axis direction from the first bead, rad;
            ``centre_plus`` / ``centre_minus`` (M, 2): centres of the two free-surface arcs
            (left / right of the axis seen from the first bead), mm; ``rho`` (M,) mm;
            ``neck`` (M,): narrowest half-width, mm.
        """
        r = self.radius[self.pair]
        ca, cb = self.center[self.pair[:, 0]], self.center[self.pair[:, 1]]
        d, e, n = bond_frames(ca, cb)
        m = meniscus(r[:, 0], r[:, 1], d, self.rho, self.contact_angle)
        base = ca + m["cx"][:, None] * e
        return {"psi": np.column_stack([m["psi_a"], m["psi_b"]]),
                "phi": np.arctan2(e[:, 1], e[:, 0]),
                "centre_plus": base + m["cy"][:, None] * n,
                "centre_minus": base - m["cy"][:, None] * n,
                "rho": np.asarray(self.rho, float), "neck": m["neck"]}

    def outlines(self, n_arc: int = 12) -> list[np.ndarray]:
        """The CCW polygon of every bond (:func:`bond_outline`)."""
        return [bond_outline(self.center[a], self.center[b], self.radius[a], self.radius[b],
                             rho, self.contact_angle, n_arc)
                for (a, b), rho in zip(self.pair, self.rho)]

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


CONTACT_ANGLE_MAX = math.radians(44.0)
"""Largest half-angle ψ of a bond's contact arc on a bead, rad: ψ = 44° is the old strip's
λ = 0.7, and it stays below the meniscus limit 90° − θ for the contact angles allowed."""


NECK_MIN = 0.1
"""Least full width of a bond's narrowest transverse section, mm, for bonds longer than
this (shorter bonds are at least as wide as long): 0.1 mm is 3 elements of 0.03 mm."""


def meniscus(ra, rb, d, rho, theta) -> dict:
    """The pendular bridge of meniscus radius ``rho`` between two disks, in the bond frame.

    Frame: bead a at the origin, bead b at ``(d, 0)``. Each free surface is an arc of
    radius ``rho`` (centre ``(cx, ±cy)``, outside the bond) that cuts both bead circles
    at the cement contact angle ``theta`` (the wedge angle of cement at the contact line):
    ``|C − c_a|² = Ra² + ρ² + 2 Ra ρ cos θ``, and the same on b. The bridge is symmetric
    about the axis. Vectorised over all arguments (mm, rad).

    Returns
    -------
    dict
        ``psi_a``, ``psi_b``: half-angles of the contact arcs on a and b (seen from each
        centre, about the axis); ``cx``, ``cy``: centre of the upper arc; ``area`` (mm²,
        by Green's theorem on the four arcs); ``neck``: half-width of the bridge at its
        narrowest transverse section, mm (NaN where ``rho`` admits no bridge).
    """
    ra, rb, d, rho = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (ra, rb, d, rho)))
    ct = math.cos(theta)
    la = np.sqrt(ra**2 + rho**2 + 2 * ra * rho * ct)
    lb = np.sqrt(rb**2 + rho**2 + 2 * rb * rho * ct)
    cx = (d**2 + la**2 - lb**2) / (2 * d)
    cy2 = la**2 - cx**2
    with np.errstate(invalid="ignore"):
        cy = np.sqrt(np.where(cy2 > 0, cy2, np.nan))
        psi_a = np.arctan2(cy, cx) - np.arccos(np.clip((ra + rho * ct) / la, -1, 1))
        psi_b = np.pi - np.arctan2(cy, cx - d) - np.arccos(np.clip((rb + rho * ct) / lb, -1, 1))
    pax, pay = ra * np.cos(psi_a), ra * np.sin(psi_a)
    pbx, pby = d - rb * np.cos(psi_b), rb * np.sin(psi_b)
    t1 = np.arctan2(pby - cy, pbx - cx)   # the upper arc runs from b to a, clockwise
    t2 = np.arctan2(pay - cy, pax - cx)
    dt = t2 - t1
    # Green's theorem on the upper half (axis, arc on b, meniscus, arc on a), doubled.
    half = (0.5 * (d * rb * np.sin(psi_b) - rb**2 * psi_b) - 0.5 * ra**2 * psi_a
            + 0.5 * (rho**2 * dt + rho * (cx * (np.sin(t2) - np.sin(t1))
                                          - cy * (np.cos(t2) - np.cos(t1)))))
    # The arc's lowest point is the neck when it lies between the contact lines.
    inside = (t2 < -np.pi / 2) & (t1 > -np.pi / 2)
    neck = np.where(inside, cy - rho, np.minimum(pay, pby))
    bad = ~((psi_a > 0) & (psi_b > 0) & (dt < 0) & (dt > -np.pi) & (neck > 0))
    area = np.where(bad, np.nan, 2 * half)
    neck = np.where(bad, np.nan, neck)
    return {"psi_a": psi_a, "psi_b": psi_b, "cx": cx, "cy": cy, "area": area, "neck": neck}


def _bisect_rho(ra, rb, d, theta, key: str, target, lo, hi, iterations: int = 60) -> np.ndarray:
    """The meniscus radius at which ``meniscus(...)[key]`` (increasing in ρ) equals
    ``target``, by bisection in log ρ within ``[lo, hi]`` (clipped to the bracket).
    ``key`` is ``"area"``, ``"neck"``, ``"psi"`` (the larger of ψa, ψb) or ``"psi_a"`` /
    ``"psi_b"``. NaN (no bridge: ρ too small) counts as below target."""
    lo = np.log(np.broadcast_to(np.asarray(lo, float), np.shape(ra)).copy())
    hi = np.log(np.broadcast_to(np.asarray(hi, float), np.shape(ra)).copy())
    target = np.broadcast_to(np.asarray(target, float), np.shape(ra))
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        m = meniscus(ra, rb, d, np.exp(mid), theta)
        v = np.maximum(m["psi_a"], m["psi_b"]) if key == "psi" else m[key]
        below = ~(v >= target)
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return np.exp(hi)


def bond_rho_range(ra, rb, d, theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Admissible meniscus radii ``[ρ_lo, ρ_hi]`` of each bond, mm.

    ``ρ_lo``: the bridge's narrowest transverse section is at least as wide as the gap
    ``d − Ra − Rb``, or :data:`NECK_MIN` when the gap is longer (neck half-width ≥
    min(gap, NECK_MIN)/2): the gap on the axis stays the thinnest section of a short bond,
    and a long bond's neck is still several elements of the finest loading mesh across.
    ``ρ_hi``: its
    contact arcs stay within :data:`CONTACT_ANGLE_MAX` on both beads.
    """
    gap = d - ra - rb
    big = 1e3 * np.maximum(ra, rb)
    lo = _bisect_rho(ra, rb, d, theta, "neck", np.minimum(gap, NECK_MIN) / 2,
                     1e-6 * np.minimum(ra, rb), big)
    hi = _bisect_rho(ra, rb, d, theta, "psi", CONTACT_ANGLE_MAX, lo, big)
    return lo, np.maximum(hi, lo)


def bond_area(ra, rb, d, rho, theta: float) -> np.ndarray:
    """Area of each pendular bond (meniscus radius ``rho``, contact angle ``theta``), mm²."""
    return meniscus(ra, rb, d, rho, theta)["area"]


def rho_from_halfwidth(ra, rb, d, w, theta: float) -> np.ndarray:
    """The meniscus radius whose contact line on the smaller bead lies at ``|t| = w``
    (``w = R sin ψ``), mm."""
    ra, rb, d, w = (np.asarray(v, dtype=float) for v in (ra, rb, d, w))
    small_a = ra <= rb
    psi = np.arcsin(np.clip(w / np.minimum(ra, rb), 0, 1))
    lo = 1e-6 * np.minimum(ra, rb)
    hi = 1e3 * np.maximum(ra, rb)
    ra_, rb_, d_, psi_ = np.broadcast_arrays(ra, rb, d, psi)
    sa = np.broadcast_to(small_a, ra_.shape)
    out = np.empty(ra_.shape)
    for flag, key in ((True, "psi_a"), (False, "psi_b")):
        m = sa == flag
        if np.any(m):
            out[m] = _bisect_rho(ra_[m], rb_[m], d_[m], theta, key, psi_[m],
                                 np.broadcast_to(lo, ra_.shape)[m],
                                 np.broadcast_to(hi, ra_.shape)[m])
    return out


def halfwidth_of(ra, rb, d, rho, theta: float) -> np.ndarray:
    """Transverse half-width of the contact line on the smaller bead, ``R sin ψ``, mm."""
    m = meniscus(ra, rb, d, rho, theta)
    return np.where(np.asarray(ra) <= np.asarray(rb), np.asarray(ra) * np.sin(m["psi_a"]),
                    np.asarray(rb) * np.sin(m["psi_b"]))


def bond_frames(ca: np.ndarray, cb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axis length d, unit axis e and unit normal n of bonds from centres ca to cb."""
    v = cb - ca
    d = np.hypot(v[..., 0], v[..., 1])
    e = v / d[..., None]
    n = np.stack([-e[..., 1], e[..., 0]], axis=-1)
    return d, e, n


def bond_outline(ca: np.ndarray, cb: np.ndarray, ra: float, rb: float, rho: float,
                 theta: float, n_arc: int = 12) -> np.ndarray:
    """A polygon (K, 2) of the pendular bond between disks (ca, ra) and (cb, rb), CCW.

    Lower meniscus a → b, contact arc on b, upper meniscus b → a, contact arc on a; each
    arc sampled with ``n_arc`` points.
    """
    d, e, n = bond_frames(np.asarray(ca, float), np.asarray(cb, float))
    m = meniscus(ra, rb, d, rho, theta)
    pa, pb, cx, cy = float(m["psi_a"]), float(m["psi_b"]), float(m["cx"]), float(m["cy"])
    if not np.isfinite(m["area"]):
        raise ValueError(f"bond_outline: rho = {rho} mm admits no bridge between these beads")
    t1 = math.atan2(rb * math.sin(pb) - cy, d - rb * math.cos(pb) - cx)
    t2 = math.atan2(ra * math.sin(pa) - cy, ra * math.cos(pa) - cx)
    s = np.linspace(0, 1, n_arc)
    upper_t = t1 + (t2 - t1) * s                       # b → a
    upper = np.column_stack([cx + rho * np.cos(upper_t), cy + rho * np.sin(upper_t)])
    arc_a_ang = pa - 2 * pa * s                        # ψa → −ψa on a
    arc_a = np.column_stack([ra * np.cos(arc_a_ang), ra * np.sin(arc_a_ang)])
    lower = upper[::-1] * np.array([1.0, -1.0])        # a → b (mirror)
    arc_b_ang = np.pi + pb - 2 * pb * s                # π+ψb → π−ψb on b
    arc_b = np.column_stack([d + rb * np.cos(arc_b_ang), rb * np.sin(arc_b_ang)])
    local = np.concatenate([lower[1:-1], arc_b, upper[1:-1], arc_a])
    pts = ca + local[:, :1] * e + local[:, 1:] * n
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


_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(z: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser (a bijective 64-bit mix), on uint64 arrays."""
    with np.errstate(over="ignore"):
        z = (z + np.uint64(0x9E3779B97F4A7C15)) & _MASK64
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
        return z ^ (z >> np.uint64(31))


@dataclass(frozen=True)
class GapLaw:
    """The target gap of every bead pair and bead–wall pair, drawn uniformly in
    ``[g_min, g_max]`` (mm) from a hash of ``(seed, i, j)``.

    Why: glass beads cemented by precipitation touch through a cement film whose
    thickness varies from contact to contact (roughness, where the film started); the
    paper gives no lower limit (§2.2: the lengths "tend towards zero"). Each pair's
    target is fixed by its indices, so the quench needs no state, and a jammed contact
    ends exactly at its own target: the contact gaps inherit this continuous law. A
    uniform law has no preferred value, so no gap value collects a peak of bonds.
    ``g_min`` > 0 keeps the thinnest bond meshable (and it is the clearance the tests
    check). The gaps of the beads held off a wall are drawn the same way, in
    ``[g_min, packing.wall_contact_gap]`` (:meth:`wall`).
    """

    g_min: float
    g_max: float
    seed: int
    n: int

    def pair(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Target gap of the unordered bead pairs (i, j), mm."""
        lo, hi = np.minimum(i, j).astype(np.uint64), np.maximum(i, j).astype(np.uint64)
        key = _splitmix64(_splitmix64(np.full(lo.shape, self.seed & 0xFFFFFFFF, np.uint64))
                          ^ (lo << np.uint64(32)) ^ hi)
        u = (_splitmix64(key) >> np.uint64(11)).astype(float) * 2.0**-53
        return self.g_min + (self.g_max - self.g_min) * u

    def wall(self, g_max: float) -> np.ndarray:
        """(N, 4) target gap of each bead to each wall (bottom, right, top, left), drawn
        uniformly in ``[g_min, g_max]``, mm."""
        i = np.repeat(np.arange(self.n), 4)
        k = np.tile(np.arange(4), self.n)
        u = (self.pair(i, self.n + k) - self.g_min) / max(self.g_max - self.g_min, 1e-300)
        return (self.g_min + (g_max - self.g_min) * u).reshape(self.n, 4)


# The quench aims a hair above each target so that the tolerance on the final overlap
# energy cannot leave a gap below its target.
_INFLATE_REL, _INFLATE_ABS = 1e-3, 1e-6


def _inflated(g: np.ndarray) -> np.ndarray:
    return g * (1 + _INFLATE_REL) + _INFLATE_ABS


def _overlap_energy(p: np.ndarray, radius: np.ndarray, i: np.ndarray, j: np.ndarray,
                    target: np.ndarray):
    """E = Σ (Ri + Rj + g_ij − dij)₊² over the candidate pairs (i, j) of targets
    ``target`` and its gradient, for positions p (N, 2)."""
    grad = np.zeros_like(p)
    dv = p[j] - p[i]
    d = np.sqrt((dv**2).sum(1))
    ov = radius[i] + radius[j] + target - d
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


def _relax(x0: np.ndarray, radius: np.ndarray, law: GapLaw, bounds, maxiter: int = 20000
           ) -> tuple[np.ndarray, float, int]:
    """Minimise the overlap energy from x0 (N, 2) within bounds; return x, E, iterations.

    The energy is scaled by 1/g_max² inside the optimiser, so that its stopping
    tolerances are relative to the gaps; an unjammed state ends at E = 0 exactly.
    """
    scale = 1.0 / law.g_max**2
    # A neighbour list with a margin (rebuilt once a bead has moved by half of it): the
    # tree query and the pair hash were two thirds of the quench's time.
    margin = 0.1 * float(radius.max())
    cutoff = 2 * radius.max() + 2 * law.g_max + margin
    cache: dict = {}

    def neighbours(p):
        ref = cache.get("ref")
        if ref is None or np.max(np.hypot(*(p - ref).T)) > 0.5 * margin:
            pairs = cKDTree(p).query_pairs(cutoff, output_type="ndarray")
            if len(pairs) == 0:
                pairs = np.zeros((0, 2), dtype=np.int64)
            cache.update(ref=p.copy(), i=pairs[:, 0], j=pairs[:, 1],
                         target=_inflated(law.pair(pairs[:, 0], pairs[:, 1])))
        return cache["i"], cache["j"], cache["target"]

    def fun(x):
        p = x.reshape(-1, 2)
        e, g = _overlap_energy(p, radius, *neighbours(p))
        return e * scale, g * scale

    res = minimize(fun, x0.ravel(), jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": maxiter, "maxcor": 20, "ftol": 1e-14, "gtol": 1e-10,
                            "maxfun": 4 * maxiter})
    return res.x.reshape(-1, 2), float(res.fun) / scale, int(res.nit)


def _energy_tolerance(law: GapLaw) -> float:
    """Largest accepted residual overlap energy, mm²: overlaps below 1e-3 of the
    smallest target gap, which the inflated targets absorb."""
    return (1e-3 * law.g_min) ** 2


def _settled(x: np.ndarray, r: np.ndarray, energy: float, law: GapLaw) -> bool:
    """Is the quench done? Every pair at its target gap (energy within tolerance), or
    jammed with every gap still at least ``g_min``: a jammed contact squeezed below its
    target keeps the gap it reached (its film is thinner), which stays in the law's range.
    """
    if energy <= _energy_tolerance(law):
        return True
    pairs = cKDTree(x).query_pairs(2 * r.max() + law.g_min, output_type="ndarray")
    if len(pairs) == 0:
        return True
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    return bool(np.all(d - r[pairs].sum(1) >= law.g_min))


def _wall_lo_hi(cut: np.ndarray, depth: float, wall_gap: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per-bead bound offsets: −depth on the walls in ``cut`` (the walls that cut it, or
    during the first quench those that may), else its own target gap to that wall."""
    off = np.where(cut, -depth, _inflated(wall_gap))
    return off, off


def _fraction_scale(radius: np.ndarray, cut: np.ndarray, depth: float, target: float
                    ) -> float:
    """The factor s such that the cut bead areas of s·radius sum to ``target``."""
    def f(s):
        return bead_areas(s * radius, cut, depth).sum() - target
    return brentq(f, 0.5, 2.0, xtol=1e-15, rtol=1e-15)


def _overlapping_beads(x: np.ndarray, r: np.ndarray, law: GapLaw) -> np.ndarray:
    """Indices of the beads closer to a neighbour than their pair's target gap."""
    pairs = cKDTree(x).query_pairs(2 * r.max() + 2 * law.g_max, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, dtype=np.int64)
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    g = _inflated(law.pair(pairs[:, 0], pairs[:, 1]))
    ov = r[pairs].sum(1) + g - d > 1e-6 * g
    return np.unique(pairs[ov])


def _relax_swapping(rng: np.random.Generator, x: np.ndarray, r: np.ndarray, law: GapLaw,
                    bounds_of, prepare, max_swaps: int) -> tuple[np.ndarray, np.ndarray,
                                                                float, int]:
    """Relax; while overlaps remain, try swapping the radii of two random beads
    (keeping the drawn radius set) and keep a swap when it lowers the energy.

    Swap moves are what lets a small, wall-dominated sample reach a dense state
    that a plain quench jams short of. Returns x, r, energy, number of swaps tried.
    """
    b = bounds_of(r)
    x, e, _ = _relax(prepare(_clip(x, b), r), r, law, b)
    tries = 0
    while not _settled(x, r, e, law) and tries < max_swaps:
        tries += 1
        # Swap a bead caught in an overlap with a smaller bead anywhere: a random pair
        # would rarely touch the jammed spot of a large sample.
        jammed = _overlapping_beads(x, r, law)
        i = int(rng.choice(jammed)) if len(jammed) else int(rng.integers(len(r)))
        smaller = np.flatnonzero(r < r[i])
        if len(smaller) == 0:
            continue
        j = int(rng.choice(smaller))
        r2 = r.copy()
        r2[[i, j]] = r2[[j, i]]
        b2 = bounds_of(r2)
        # A short relax tells a promising swap; jammed states are not polished.
        x2, e2, _ = _relax(prepare(_clip(x, b2), r2), r2, law, b2, maxiter=300)
        if e2 < e:
            x, r, e = x2, r2, e2
    return x, r, e, tries


def place_beads(rng: np.random.Generator, radius: np.ndarray, width: float, height: float,
                law: GapLaw, depth: float, contact_gap: float, target_area: float,
                contact_fraction: float = 1.0, max_swaps: int | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Quench random centres to a state where every pair keeps its target gap; cut the
    wall beads.

    A share ``contact_fraction`` of the beads may touch each wall (:func:`_wall_contacts`):
    their centres may come within ``R − depth`` of it; those within ``contact_gap`` of it
    after the first quench are put onto it and cut flat. Every other bead keeps its own
    target gap to the wall.

    ``max_swaps`` bounds the radius-swap trials (default ``40000 / N`` within
    [100, 1000], so that an unreachable fraction fails within ~30 s at paper scale).
    Returns centres (N, 2), final radii (rescaled to ``target_area``), cut (N, 4), info.
    """
    n = len(radius)
    if max_swaps is None:
        max_swaps = max(100, min(1000, 40000 // max(n, 1)))
    info: dict = {"swaps": 0}
    t0 = time.perf_counter()
    # Which beads may be cut by each wall is drawn first, so that the others meet the
    # walls at their own target gaps from the first quench on (no re-jamming after it).
    wall_gap = law.wall(max(contact_gap, law.g_min))
    may_cut = _wall_contacts(np.ones((n, 4), dtype=bool), law, contact_fraction)
    lo, hi = _wall_lo_hi(may_cut, depth, wall_gap)
    x = np.column_stack([rng.uniform(0, width, n), rng.uniform(0, height, n)])
    r = radius
    # Grow to full size in a few stages; each starts nearly overlap-free, so the
    # quench stays easy close to jamming.
    energy = np.inf
    for grow in (0.9, 0.96, 1.0):
        rg = r * grow
        b = _bounds(rg, width, height, lo, hi)
        x, energy, _ = _relax(_clip(x, b), rg, law, b)
    if not _settled(x, r, energy, law):
        x, r, energy, tries = _relax_swapping(
            rng, x, r, law, lambda rr: _bounds(rr, width, height, lo, hi),
            lambda xx, rr: xx, max_swaps)
        info["swaps"] += tries
    info["quench_energy"] = energy
    if not _settled(x, r, energy, law):
        raise PackingError(
            f"packing: could not separate {n} beads at this packing fraction "
            f"(residual overlap energy {energy:.3g} mm²); lower packing.packing_fraction "
            "or packing.g_max")
    # Walls: beads closer than contact_gap are put onto the wall and cut by it; every
    # other bead keeps its own target gap to each wall. The radii are rescaled so that
    # the cut areas hit the fraction exactly.
    cut = _near_walls(x, r, width, height, contact_gap) & may_cut
    # Every wall holds the sample: a wall left without a contact takes its nearest bead.
    gaps = np.stack([x[:, 1] - r, width - x[:, 0] - r, height - x[:, 1] - r, x[:, 0] - r], 1)
    for k in range(4):
        if not cut[:, k].any():
            cut[int(np.argmin(gaps[:, k])), k] = True
    for _it in range(8):
        s = _fraction_scale(r, cut, depth, target_area)
        r = r * s
        lo, hi = _wall_lo_hi(cut, depth, wall_gap)
        x, r, energy, tries = _relax_swapping(
            rng, x, r, law, lambda rr, lo=lo, hi=hi: _bounds(rr, width, height, lo, hi, cut),
            lambda xx, rr: _pin(xx, rr, width, height, cut, depth), max_swaps)
        info["swaps"] += tries
        x = _pin(x, r, width, height, cut, depth)
        if _settled(x, r, energy, law) and abs(s - 1) < 1e-12:
            break
    else:
        raise PackingError("packing: wall contacts did not settle; lower "
                           "packing.packing_fraction or change packing.seed")
    if not _settled(x, r, energy, law):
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


def _wall_contacts(near: np.ndarray, law: GapLaw, fraction: float) -> np.ndarray:
    """Which beads may be cut flat by each wall (``near``: (N, 4) candidates).

    Each bead may touch a wall with probability ``fraction``, drawn from a hash of the
    bead and the wall (independent of its target gap); the others stay off that wall at
    their own target gaps, continuous down to ``g_min``, so that new bead–wall contacts
    come in from the first steps of a compression, as in the paper (§3.3).
    """
    n = near.shape[0]
    u = (law.pair(np.repeat(np.arange(n), 4), 2 * n + np.tile(np.arange(4), n))
         - law.g_min) / max(law.g_max - law.g_min, 1e-300)
    return near & (u.reshape(n, 4) < fraction)


def _near_walls(x, r, width, height, contact_gap) -> np.ndarray:
    """(N, 4): is each bead closer than ``contact_gap`` to each wall?"""
    gaps = np.stack([x[:, 1] - r, width - x[:, 0] - r, height - x[:, 1] - r, x[:, 0] - r], 1)
    return gaps < contact_gap


# ----------------------------------------------------------------------------- bonds


def candidate_pairs(center: np.ndarray, radius: np.ndarray, clearance: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Bead pairs sorted by gap whose axis between the two surfaces is clear of
    every third bead by at least ``clearance``. Returns pairs (P, 2) and gaps (P,)."""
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
        near = tree.query_ball_point(mid, 0.5 * gap[k] + rmax + clearance)
        for m in near:
            if m in (a, b):
                continue
            dist = _point_segment_distance(center[m][None], pa[None], pb[None])[0, 0]
            if dist < radius[m] + clearance:
                keep[k] = False
                break
    return pairs[keep], gap[keep]


@dataclass
class _BondSet:
    """The chosen pairs with their frames, for the width calibration."""

    center: np.ndarray
    radius: np.ndarray
    pair: np.ndarray
    theta: float

    def __post_init__(self) -> None:
        r = self.radius[self.pair]
        self.ra, self.rb = r[:, 0], r[:, 1]
        self.d = np.hypot(*(self.center[self.pair[:, 1]] - self.center[self.pair[:, 0]]).T)
        self.rho_lo, self.rho_hi = bond_rho_range(self.ra, self.rb, self.d, self.theta)

    def geometry(self, rho: np.ndarray) -> dict:
        return meniscus(self.ra, self.rb, self.d, rho, self.theta)

    def rho_for(self, key: str, target: np.ndarray, idx: np.ndarray | None = None
                ) -> np.ndarray:
        """ρ (within the admissible range) where ``key`` reaches ``target``."""
        s = slice(None) if idx is None else idx
        return _bisect_rho(self.ra[s], self.rb[s], self.d[s], self.theta, key, target,
                           self.rho_lo[s], self.rho_hi[s])


def _third_bead_caps(bs: _BondSet, clearance: float) -> np.ndarray:
    """Largest ρ (≤ ρ_hi) keeping each bond ≥ ``clearance`` from every third bead."""
    center, radius, pair = bs.center, bs.radius, bs.pair
    tree = cKDTree(center)
    caps = bs.rho_hi.copy()
    for k, (a, b) in enumerate(pair):
        mid = 0.5 * (center[a] + center[b])
        reach = 0.5 * bs.d[k] + 2 * radius.max() + clearance
        others = [m for m in tree.query_ball_point(mid, reach) if m not in (a, b)]
        if not others:
            continue

        def clear(rho, k=k, a=a, b=b, others=others):
            poly = bond_outline(center[a], center[b], radius[a], radius[b], rho, bs.theta)
            pa, pb = poly, np.roll(poly, -1, axis=0)
            dist = _point_segment_distance(center[others], pa, pb).min(axis=1)
            return np.all(dist >= radius[others] + clearance)

        if clear(caps[k]):
            continue
        lo, hi = math.log(bs.rho_lo[k]), math.log(caps[k])
        if not clear(bs.rho_lo[k]):
            caps[k] = bs.rho_lo[k]
            continue
        for _ in range(24):
            mid_r = 0.5 * (lo + hi)
            lo, hi = (mid_r, hi) if clear(math.exp(mid_r)) else (lo, mid_r)
        caps[k] = math.exp(lo)
    return caps


def _shared_bead_conflicts(radius, pair, center) -> tuple[np.ndarray, ...]:
    """Every pair of bonds (k, m) on a common bead i with their angular distance α, and
    which end (0 or 1) of each bond the bead is."""
    dv = center[pair[:, 1]] - center[pair[:, 0]]
    ang = np.arctan2(dv[:, 1], dv[:, 0])
    ends = np.concatenate([pair[:, 0], pair[:, 1]])
    bond = np.concatenate([np.arange(len(pair)), np.arange(len(pair))])
    side = np.concatenate([np.zeros(len(pair), np.int64), np.ones(len(pair), np.int64)])
    direction = np.concatenate([ang, ang + np.pi])
    order = np.argsort(ends, kind="stable")
    ends, bond, direction, side = ends[order], bond[order], direction[order], side[order]
    ks, ms, sk, sm, alphas, beads = [], [], [], [], [], []
    starts = np.searchsorted(ends, np.arange(len(radius)))
    stops = np.searchsorted(ends, np.arange(len(radius)), side="right")
    for i in range(len(radius)):
        idx = np.arange(starts[i], stops[i])
        if len(idx) < 2:
            continue
        p, q = np.triu_indices(len(idx), 1)
        ks.append(bond[idx[p]])
        ms.append(bond[idx[q]])
        sk.append(side[idx[p]])
        sm.append(side[idx[q]])
        diff = direction[idx[p]] - direction[idx[q]]
        alphas.append(np.abs((diff + np.pi) % (2 * np.pi) - np.pi))
        beads.append(np.full(len(p), i))
    if not ks:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, e, np.zeros(0), e
    return (np.concatenate(ks), np.concatenate(ms), np.concatenate(sk), np.concatenate(sm),
            np.concatenate(alphas), np.concatenate(beads))


def _resolve_shared_bead(bs: _BondSet, rho: np.ndarray, conflicts, clearance: float,
                         passes: int = 100) -> np.ndarray:
    """Shrink meniscus radii so that bonds on one bead are separated on its surface.

    Bonds k, m on bead i at angular distance α (axis directions seen from i) need
    ψk + ψm + clearance/Ri ≤ α, ψ their contact half-angles on i. Each violated
    constraint asks both angles to shrink by the factor that fits it exactly; a bond
    takes the smallest angle asked of it on each bead; repeated until no conflict
    remains (radii only decrease).
    """
    k, m, sk, sm, alpha, bead = conflicts
    rho = rho.copy()
    if len(k) == 0:
        return rho
    room = np.maximum(alpha - clearance / bs.radius[bead], 0.0)
    for _ in range(passes):
        g = bs.geometry(rho)
        psi = np.column_stack([g["psi_a"], g["psi_b"]])
        pk_, pm_ = psi[k, sk], psi[m, sm]
        over = pk_ + pm_ > room * (1 + 1e-9) + 1e-12
        if not np.any(over):
            return rho
        fac = room[over] / (pk_[over] + pm_[over])
        want = psi.copy()
        np.minimum.at(want, (k[over], sk[over]), fac * pk_[over])
        np.minimum.at(want, (m[over], sm[over]), fac * pm_[over])
        new = rho.copy()
        for s, key in ((0, "psi_a"), (1, "psi_b")):
            idx = np.flatnonzero(want[:, s] < psi[:, s])
            if len(idx):
                # Bisection ends on the upper side: step just below the angle asked.
                r = bs.rho_for(key, want[idx, s] * (1 - 1e-9), idx)
                new[idx] = np.minimum(new[idx], r * (1 - 1e-9))
        rho = np.maximum(new, bs.rho_lo)
        if np.all(new[np.unique(np.concatenate([k[over], m[over]]))]
                  <= bs.rho_lo[np.unique(np.concatenate([k[over], m[over]]))]):
            break
    g = bs.geometry(rho)
    psi = np.column_stack([g["psi_a"], g["psi_b"]])
    if np.any(psi[k, sk] + psi[m, sm] > room * (1 + 1e-6) + 1e-9):
        raise PackingError("packing: bonds on one bead cannot be separated on its surface; "
                           "lower packing.n_bonds or packing.bond_clearance")
    return rho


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


def select_pairs(center, radius, n_bonds: int, clearance: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The ``n_bonds`` unobstructed pairs of smallest gap whose bond axes do not
    cross (nor come within ``clearance`` of) an already chosen bond's axis."""
    pairs, gaps = candidate_pairs(center, radius, clearance)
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
            if len(c) and _segment_distance(p0[k], p1[k], p0[c], p1[c]).min() < clearance:
                continue
        chosen.append(k)
    if len(chosen) < n_bonds:
        raise PackingError(
            f"packing.n_bonds = {n_bonds} is more than this packing can hold: only "
            f"{len(chosen)} bead pairs can be bonded without a bond crossing a bead or "
            f"another bond (try packing.n_bonds <= {len(chosen)})")
    idx = np.asarray(chosen)
    return np.sort(pairs[idx], axis=1), gaps[idx]


def cement_shares(radius: np.ndarray, pair: np.ndarray) -> np.ndarray:
    """Each bond's share of the cement, mm: ``2π (Ra/na + Rb/nb)``, n the bead's bond count.

    The contact-cement scheme of Dvorkin et al. (1994, their scheme 2): the cement
    precipitates as a coat of uniform thickness τ on the grain surfaces and gathers at
    the grain's contacts, so bond ``j`` receives the area ``τ · share_j`` (2D: the coat of
    a bead of perimeter 2πR shared by its n bonds). Large beads with few bonds give
    wide bonds; the same cement spans a narrower bond across a longer gap.
    """
    count = np.bincount(pair.ravel(), minlength=len(radius))
    per_bead = 2 * np.pi * radius / np.maximum(count, 1)
    return per_bead[pair[:, 0]] + per_bead[pair[:, 1]]


def make_bonds(center: np.ndarray, radius: np.ndarray, cut: np.ndarray, bead_area_total: float,
               n_bonds: int, ratio: float, clearance: float, theta: float
               ) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """Choose the bonded pairs and size each bond from its cement share.

    Bond ``j`` gets the cement area ``τ · share_j`` (:func:`cement_shares`) and the
    meniscus radius whose area it is, within ``[ρ_lo, cap]``: the cap keeps its contact
    arcs within :data:`CONTACT_ANGLE_MAX`, the bond ``clearance`` from third beads and
    from the other bonds, and the bonds on one bead apart on its surface. The coat
    thickness τ is calibrated (Brent) so that Σ bond area / Σ bead area = ``ratio``;
    the cement a capped bond cannot hold is lost to it and τ rises to make up for it.

    Returns pair (M, 2), rho (M,), τ (mm), info.
    """
    t0 = time.perf_counter()
    pair, gaps = select_pairs(center, radius, n_bonds, clearance)
    bs = _BondSet(center=center, radius=radius, pair=pair, theta=theta)
    caps = np.minimum(_third_bead_caps(bs, clearance), bs.rho_hi)
    conflicts = _shared_bead_conflicts(radius, pair, center)
    share = cement_shares(radius, pair)
    target = ratio * bead_area_total
    area_lo = bs.geometry(bs.rho_lo)["area"]

    def radii(tau):
        a_cap = bs.geometry(caps)["area"]
        want = np.clip(tau * share, area_lo, a_cap)
        rho = np.minimum(bs.rho_for("area", want), caps)
        return _resolve_shared_bead(bs, rho, conflicts, clearance)

    def total(tau):
        return float(np.sum(bs.geometry(radii(tau))["area"]))

    if area_lo.sum() > target:
        raise PackingError(
            f"packing.bond_bead_area_ratio = {ratio}: the {n_bonds} narrowest admissible "
            f"bonds already hold {area_lo.sum() / bead_area_total:.4f}")
    n_fix = 0
    tau_hi = 10 * target / share.sum()
    for _attempt in range(20):
        top = total(tau_hi)
        if top < target * (1 - 1e-9):
            raise PackingError(
                f"packing.bond_bead_area_ratio = {ratio}: the {n_bonds} bonds reach at most "
                f"{top / bead_area_total:.4f} (contact arcs within "
                f"{math.degrees(CONTACT_ANGLE_MAX):.0f}° and packing.bond_clearance = "
                f"{clearance} mm from their neighbours)")
        tau = brentq(lambda v: total(v) - target, 0.0, tau_hi, xtol=1e-14, rtol=1e-12)
        rho = radii(tau)
        # Bonds that do not share a bead may still come too close: cap both, recalibrate.
        tmp = Packing(center=center, radius=radius, cut=cut, pair=pair,
                      halfwidth=np.zeros(len(pair)), width=0.0, height=0.0, wall_cut=0.0,
                      g_min=0.0, lam=tau, seed=0, contact_angle=theta, rho=rho)
        bad = [(k, m) for k, m in bond_overlaps(tmp, clearance)
               if not np.isin(pair[k], pair[m]).any()]
        if not bad:
            break
        for k, m in bad:
            for j in (k, m):
                caps[j] = max(bs.rho_lo[j], min(caps[j], 0.8 * rho[j]))
        n_fix += len(bad)
    else:
        raise PackingError("packing: could not separate neighbouring bonds; lower "
                           "packing.bond_bead_area_ratio or packing.n_bonds")
    area = bs.geometry(rho)["area"]
    info = {"gap_threshold_mm": float(gaps.max()),
            "cement_coat_mm": float(tau),
            "bonds_capped": int(np.sum(area < tau * share * (1 - 1e-6))),
            "bonds_at_min_width": int(np.sum(rho <= bs.rho_lo * (1 + 1e-9))),
            "neighbour_bond_fixes": n_fix,
            "bond_time_s": round(time.perf_counter() - t0, 3)}
    return pair, rho, float(tau), info


def bond_overlaps(pk: Packing, margin: float | None = None) -> list[tuple[int, int]]:
    """Pairs of bonds whose outlines intersect or come closer than ``margin``
    (default ``0``) — a check; :func:`generate_packing` guarantees none share a bead."""
    margin = 0.0 if margin is None else margin
    polys = pk.outlines()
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
    law = GapLaw(g_min=p.g_min, g_max=p.g_max, seed=p.seed, n=p.n_beads)
    theta = math.radians(p.bond_contact_angle)
    try:
        with single_thread_blas():
            center, radius, cut, info = place_beads(rng, radius, c.width, c.height, law,
                                                    p.wall_cut, p.wall_contact_gap, target,
                                                    p.wall_contact_fraction)
    except PackingError as exc:
        raise PackingError(f"packing.packing_fraction = {p.packing_fraction} with "
                           f"packing.g_max = {p.g_max} mm, {p.n_beads} beads in "
                           f"{c.width} × {c.height} mm: {exc}") from None
    pk_area = bead_areas(radius, cut, p.wall_cut).sum()
    pair, rho, tau, binfo = make_bonds(center, radius, cut, pk_area, p.n_bonds,
                                       p.bond_bead_area_ratio, p.bond_clearance, theta)
    info.update(binfo)
    info["total_time_s"] = round(time.perf_counter() - t0, 3)
    r = radius[pair]
    d = np.hypot(*(center[pair[:, 1]] - center[pair[:, 0]]).T)
    pk = Packing(center=center, radius=radius, cut=cut, pair=pair,
                 halfwidth=halfwidth_of(r[:, 0], r[:, 1], d, rho, theta),
                 width=c.width, height=c.height, wall_cut=p.wall_cut, g_min=p.g_min,
                 lam=tau, seed=p.seed, info=info, contact_angle=theta, rho=rho)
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
        principal direction; the length–angle correlation: the correlations of the
        length with cos 2θ and sin 2θ and their norm (an orientation dependence of the
        lengths has a 2θ harmonic; for M independent bonds the norm² · M is ~ χ²₂, so
        its rms is √(2/M)); the largest share of bonds in one 2-µm window of lengths
        (``length_densest_2um_fraction``: a gap floor or a jamming skin shows as a peak);
        the smallest gap to each wall of the beads it does not cut
        (``wall_gap_min_mm``); and summary numbers (count, fraction, ratio, gaps below
        0.05 mm, wall beads).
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
    s2 = np.sin(2 * th)
    corr = float(np.corrcoef(ln, c2)[0, 1]) if np.std(ln) > 0 else 0.0
    corr_s = float(np.corrcoef(ln, s2)[0, 1]) if np.std(ln) > 0 else 0.0
    coord = np.bincount(pk.pair.ravel(), minlength=pk.n_beads)
    srt = np.sort(ln)
    window = 0.002
    dense = np.searchsorted(srt, srt + window, side="right") - np.arange(len(srt))
    wg = pk.wall_gaps()
    off = np.where(pk.cut, np.inf, wg)
    wall_min = {w: float(off[:, k].min()) for k, w in enumerate(WALLS)}
    return {
        "n_beads": pk.n_beads, "n_bonds": pk.n_bonds,
        "packing_fraction": pk.packing_fraction,
        "bond_bead_area_ratio": pk.bond_bead_area_ratio,
        "bond_total_area_ratio": float(pk.area.sum() / (pk.width * pk.height)),
        "radius_min_mm": float(pk.radius.min()), "radius_max_mm": float(pk.radius.max()),
        "angle": th, "length": ln,
        "polar_edges": pe, "polar_density": pd,
        "length_edges": le, "length_density": ld,
        "fabric_tensor": F, "fabric_anisotropy": aniso,
        "fabric_direction_rad": float(np.mod(np.arctan2(evec[1, 1], evec[0, 1]), np.pi)),
        "length_cos2theta_correlation": corr,
        "length_sin2theta_correlation": corr_s,
        "length_angle_correlation": float(math.hypot(corr, corr_s)),
        "length_densest_2um_fraction": float(dense.max() / len(srt)),
        "length_fraction_below_0.05mm": float(np.mean(ln < 0.05)),
        "wall_gap_min_mm": wall_min,
        "cement_coat_mm": pk.lam,
        "contact_angle_deg": math.degrees(pk.contact_angle),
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
    wg = min(stats["wall_gap_min_mm"].values())
    return (f"pack: {stats['n_beads']} beads, fraction {stats['packing_fraction']:.4f}, "
            f"{stats['n_bonds']} bonds, bond/bead area "
            f"{100 * stats['bond_bead_area_ratio']:.2f} %, lengths "
            f"{1e3 * stats['length_min_mm']:.1f}-{1e3 * stats['length_max_mm']:.0f} µm "
            f"(median {1e3 * stats['length_median_mm']:.1f} µm, "
            f"{100 * stats['length_fraction_below_0.05mm']:.0f} % < 50 µm, densest 2-µm "
            f"window {100 * stats['length_densest_2um_fraction']:.1f} %), fabric anisotropy "
            f"{stats['fabric_anisotropy']:.3f}, wall beads b/r/t/l "
            f"{w['bottom']}/{w['right']}/{w['top']}/{w['left']}, nearest free bead "
            f"{1e3 * wg:.1f} µm from a wall")


# ----------------------------------------------------------------------------- files


def write_packing(pk: Packing, path: str | Path, cfg) -> Path:
    """Write ``packing.h5`` (atomic, with provenance).

    Layout: ``beads/center`` (N, 2) mm, ``beads/radius`` (N,) mm, ``beads/area`` (N,)
    mm², ``beads/cut`` (N, 4) bool (bottom, right, top, left); ``bonds/pair`` (M, 2),
    ``bonds/area`` mm², ``bonds/angle`` rad in [0, π), ``bonds/length`` mm,
    ``bonds/halfwidth`` mm (contact line on the smaller bead), ``bonds/meniscus_radius``
    mm, ``bonds/contact_half_angle`` (M, 2) rad, ``bonds/neck_halfwidth`` mm;
    ``stats/...`` (the Figure 2 numbers, with units in attributes); root attributes
    ``width``, ``height``, ``packing_fraction``, ``seed``, ``wall_cut``, ``g_min``,
    ``lambda`` and ``cement_coat_mm`` (both the cement coat τ), ``contact_angle_rad``,
    ``bond_bead_area_ratio`` and the provenance.
    """
    from .store import atomic_h5, provenance

    stats = fabric_statistics(pk)
    path = Path(path)
    with atomic_h5(path, provenance(cfg)) as f:
        f.attrs.update({"width": pk.width, "height": pk.height,
                        "packing_fraction": pk.packing_fraction, "seed": pk.seed,
                        "wall_cut": pk.wall_cut, "g_min": pk.g_min, "lambda": pk.lam,
                        "cement_coat_mm": pk.lam,
                        "contact_angle_rad": pk.contact_angle,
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
        g["meniscus_radius"] = pk.rho
        geo = pk.bond_geometry()
        g["contact_half_angle"] = geo["psi"]
        g["neck_halfwidth"] = geo["neck"]
        s = f.create_group("stats")
        for key in ("polar_edges", "polar_density", "length_edges", "length_density",
                    "fabric_tensor"):
            s[key] = stats[key]
        s.attrs.update({k: v for k, v in stats.items()
                        if isinstance(v, (int, float)) and not isinstance(v, bool)})
        s.attrs["beads_on_wall_json"] = json.dumps(stats["beads_on_wall"])
        s.attrs["wall_gap_min_mm_json"] = json.dumps(stats["wall_gap_min_mm"])
        s.attrs["units"] = ("polar_density 1/rad over [0, 2π) counting θ and θ+π; "
                            "length_density 1/mm; lengths mm")
        # every dataset with a unit says it (docs/outputs.md)
        for name, unit in (("beads/center", "mm"), ("beads/radius", "mm"),
                           ("beads/area", "mm2"), ("bonds/area", "mm2"), ("bonds/angle", "rad"),
                           ("bonds/length", "mm"), ("bonds/halfwidth", "mm"),
                           ("bonds/meniscus_radius", "mm"), ("bonds/contact_half_angle", "rad"),
                           ("bonds/neck_halfwidth", "mm"), ("stats/polar_edges", "rad"),
                           ("stats/polar_density", "1/rad"), ("stats/length_edges", "mm"),
                           ("stats/length_density", "1/mm"), ("stats/fabric_tensor", "1")):
            f[name].attrs["units"] = unit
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
                       info=json.loads(a.get("info_json", "{}")),
                       contact_angle=float(a.get("contact_angle_rad", math.radians(30.0))),
                       rho=(f["bonds/meniscus_radius"][...] if "bonds/meniscus_radius" in f
                            else None))


def pack_stage(cfg, out_dir: str | Path) -> Path:
    """Generate the packing, write ``DIR/packing.h5``, log a one-line summary; return the
    path of ``packing.h5`` (Figure 2 is the report's, ``DIR/report/fig02_packing.png``)."""
    out_dir = Path(out_dir)
    pk = generate_packing(cfg)
    path = write_packing(pk, out_dir / "packing.h5", cfg)
    stats = fabric_statistics(pk)
    LOGGER.info(summary_line(stats) + f" ({pk.info['total_time_s']:.1f} s) → {path}")
    return path
