"""gmsh meshes of the cemented sample, written as MSH 2.2 for FreeFEM's ``gmshload``.

Two meshes per run, both conforming at every bead/bond interface:

``DIR/mesh/loading.msh``
    graded (Figure 3 of the paper): ``mesh.h_fine`` in the bonds and the bead
    peripheries, growing to ``mesh.h_coarse`` in the bead cores over
    ``mesh.grading_distance``.
``DIR/mesh/wave.msh``
    uniform, size ``mesh.h_wave`` (Figure 8).

The mesh contract (gmsh physical groups = FreeFEM labels and regions):

* region of bead ``i`` (0-based) → tag ``1 + i``; bond ``j`` → ``BOND_TAG0 + j``
  (``region >= 100001`` ⇔ bond material); the ``block`` preset is one region
  ``100001`` covering the whole cell;
* curves: walls bottom 1, right 2, top 3, left 4 (the parts of the sample's boundary
  on each wall), 5 bead/bond interfaces, 6 the free surface facing the void.

Geometry (default ``kernel="geo"``): every curve is computed analytically and shared
by construction — bead circles split at the ends of their bond interfaces and wall
cuts, bonds bounded by their two interface arcs and two straight sides — so the
interfaces are conforming without any boolean operation (0.1 s at paper scale).
``kernel="occ"`` builds the same shapes with OpenCASCADE (disks cut by the walls,
strips cut by their disks, one ``fragment``, physical groups assigned after it) as a
cross-check; it takes ~8 s at paper scale. The 1D mesh of every curve is prescribed
(uniform spacing: ``h_fine`` on bond curves, the periphery size elsewhere), which
keeps gmsh from integrating the size field along 5000 curves (30 s); the 2D mesh
follows Distance + Threshold fields. Triangles are checked counter-clockwise
(signed area > 0) and reversed per surface if needed; element quality is gmsh's
minimum SICN.

Sizes. Loading mesh: ``mesh.h_fine`` on the bonds' curves (interfaces and sides),
``periphery_factor · h_fine`` on the beads' free surfaces, both growing linearly to
``mesh.h_coarse`` over ``mesh.grading_distance``. Wave mesh: ``mesh.h_wave``
everywhere except the bonds, meshed at ``wave_bond_factor · h_wave`` (a 10-µm-thick
bond meshed at ``h_wave`` would be slivers), back to ``h_wave`` within ``2 h_wave``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .store import atomic_write_text

BOND_TAG0 = 100001
WALL_TAGS = {"bottom": 1, "right": 2, "top": 3, "left": 4}
INTERFACE_TAG = 5
FREE_TAG = 6

# gmsh is a process-wide singleton and not thread-safe: serialise every session.
_GMSH_LOCK = threading.Lock()


# ----------------------------------------------------------------------------- gmsh session


@contextlib.contextmanager
def gmsh_session(verbose: bool = False, threads: int = 1) -> Iterator[object]:
    """An initialised gmsh with one empty model, finalised on exit (even on error).

    ``interruptible=False`` keeps gmsh from installing a SIGINT handler, which
    fails outside the main thread and would steal Ctrl-C from Python. gmsh's own
    initialisation still resets SIGTERM to its default action in the C library, behind
    Python's back (seen with gmsh 4.15: the CLI's SIGTERM handler then no longer ran, a
    killed run died without a word in its log): Python's handlers are installed again.
    """
    import gmsh

    with _GMSH_LOCK:
        handlers = _python_signal_handlers()
        try:
            gmsh.initialize(readConfigFiles=False, interruptible=False)
        except TypeError:  # older gmsh without the keyword
            gmsh.initialize(readConfigFiles=False)
        _reinstall(handlers)
        try:
            gmsh.option.setNumber("General.Terminal", 1 if verbose else 0)
            gmsh.option.setNumber("General.Verbosity", 5 if verbose else 1)
            gmsh.option.setNumber("General.NumThreads", threads)
            gmsh.option.setNumber("Mesh.MaxNumThreads2D", threads)
            gmsh.model.add("cemgran")
            yield gmsh
        finally:
            gmsh.finalize()
            _reinstall(handlers)


def _python_signal_handlers() -> dict:
    """Python's handlers of SIGINT and SIGTERM (none outside the main thread, where
    they cannot be set)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}


def _reinstall(handlers: dict) -> None:
    """Set these handlers again at the C library's level, where gmsh changed them."""
    for signum, handler in handlers.items():
        if handler is not None:          # None: set outside Python, nothing to restore
            signal.signal(signum, handler)


# ----------------------------------------------------------------------------- MSH reading


@dataclass
class Msh:
    """A 2D MSH 2.2 mesh as arrays (0-based node indices).

    Attributes
    ----------
    nodes : ndarray (n, 2)
        Node coordinates, mm.
    triangles : ndarray (m, 3)
        Node indices of the 3-node triangles.
    triangle_tags : ndarray (m,)
        Physical (region) tag of each triangle.
    edges : ndarray (k, 2)
        Node indices of the 2-node line elements.
    edge_tags : ndarray (k,)
        Physical (label) tag of each line element.
    """

    nodes: np.ndarray
    triangles: np.ndarray
    triangle_tags: np.ndarray
    edges: np.ndarray
    edge_tags: np.ndarray

    def signed_areas(self) -> np.ndarray:
        """Signed area of each triangle, mm² (> 0 for counter-clockwise)."""
        return triangle_signed_areas(self.nodes, self.triangles)

    def region_areas(self) -> dict[int, float]:
        """Total area of each region tag, mm²."""
        a = self.signed_areas()
        tags, inv = np.unique(self.triangle_tags, return_inverse=True)
        sums = np.bincount(inv, weights=a, minlength=len(tags))
        return {int(t): float(s) for t, s in zip(tags, sums)}

    def edge_lengths(self) -> dict[int, float]:
        """Total length of the line elements of each label, mm."""
        d = self.nodes[self.edges[:, 1]] - self.nodes[self.edges[:, 0]]
        ln = np.hypot(d[:, 0], d[:, 1])
        tags, inv = np.unique(self.edge_tags, return_inverse=True)
        sums = np.bincount(inv, weights=ln, minlength=len(tags))
        return {int(t): float(s) for t, s in zip(tags, sums)}


def triangle_signed_areas(nodes: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Signed areas of triangles (positive when counter-clockwise)."""
    p0, p1, p2 = (nodes[triangles[:, k]] for k in range(3))
    return 0.5 * ((p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1])
                  - (p2[:, 0] - p0[:, 0]) * (p1[:, 1] - p0[:, 1]))


def read_msh(path: str | Path) -> Msh:
    """Read an ASCII MSH 2.2 file (the format written by :func:`mesh_stage`).

    Only 2-node lines (type 1) and 3-node triangles (type 2) are kept; the first
    element tag (the physical group) is returned as the element's tag. A
    ``$CemgranScale`` section (the FreeFEM programs' meshes, ``edp/mesh_file.idp``) gives
    the factor the coordinates were written times; they are divided by it.
    """
    path = Path(path)
    lines = path.read_text().split("\n")
    scale = 1.0
    nodes = None
    tris = ttags = edges = etags = None
    fmt_ok = False
    i = 0
    while i < len(lines):
        head = lines[i].strip()
        if head == "$MeshFormat":
            version, binary = lines[i + 1].split()[:2]
            if not version.startswith("2."):
                raise ValueError(f"{path}: MSH version {version}, expected 2.2")
            if binary != "0":
                raise ValueError(f"{path}: binary MSH is not supported")
            fmt_ok = True
            i += 2
        elif head == "$CemgranScale":
            scale = float(lines[i + 1])
            i += 2
        elif head == "$Nodes":
            n = int(lines[i + 1])
            block = np.array(" ".join(lines[i + 2:i + 2 + n]).split(), dtype=float)
            block = block.reshape(n, 4)
            ids = block[:, 0].astype(np.int64)
            lookup = np.full(ids.max() + 1, -1, dtype=np.int64)
            lookup[ids] = np.arange(n)
            nodes = block[:, 1:3].copy()
            i += 2 + n
        elif head == "$Elements":
            n = int(lines[i + 1])
            rows = lines[i + 2:i + 2 + n]
            # Element lines differ in length: index the flat token array by line offsets.
            counts = np.array([r.strip().count(" ") + 1 for r in rows], dtype=np.int64)
            flat = np.array(" ".join(r.strip() for r in rows).split(), dtype=np.int64)
            off = np.concatenate([[0], np.cumsum(counts)[:-1]])
            etype, ntags = flat[off + 1], flat[off + 2]
            tag = np.where(ntags > 0, flat[off + 3], 0)
            start = off + 3 + ntags
            t = etype == 2
            e = etype == 1
            tris = lookup[flat[start[t][:, None] + np.arange(3)]]
            ttags = tag[t]
            edges = lookup[flat[start[e][:, None] + np.arange(2)]]
            etags = tag[e]
            i += 2 + n
        else:
            i += 1
    if not fmt_ok or nodes is None or tris is None:
        raise ValueError(f"{path}: not an MSH 2.2 mesh")
    if scale != 1.0:
        nodes /= scale
    return Msh(nodes=nodes, triangles=tris.reshape(-1, 3), triangle_tags=ttags,
               edges=edges.reshape(-1, 2), edge_tags=etags)


# ----------------------------------------------------------------------------- geometry


@dataclass
class Geometry:
    """The tagged entities of one built gmsh model (after fragment).

    Attributes
    ----------
    regions : dict
        Physical region tag → list of gmsh surface tags.
    curves : dict
        Physical curve tag (1..6) → list of gmsh curve tags.
    bond_curves : list of int
        gmsh curves bounding bonds (the graded mesh is fine near them).
    bead_curves : list of int
        gmsh curves bounding beads (bead peripheries are fine too).
    """

    regions: dict[int, list[int]]
    curves: dict[int, list[int]]
    bond_curves: list[int]
    bead_curves: list[int]


def _classify_boundary_curves(gmsh, width: float, height: float,
                              tol: float) -> dict[int, int]:
    """Map every boundary curve on a wall line to its wall tag (1..4)."""
    out = {}
    for _dim, c in gmsh.model.getEntities(1):
        x0, y0, _z0, x1, y1, _z1 = gmsh.model.getBoundingBox(1, c)
        if abs(y1 - y0) < tol and abs(y0) < tol:
            out[c] = WALL_TAGS["bottom"]
        elif abs(y1 - y0) < tol and abs(y0 - height) < tol:
            out[c] = WALL_TAGS["top"]
        elif abs(x1 - x0) < tol and abs(x0) < tol:
            out[c] = WALL_TAGS["left"]
        elif abs(x1 - x0) < tol and abs(x0 - width) < tol:
            out[c] = WALL_TAGS["right"]
    return out


def build_block(gmsh, width: float, height: float) -> Geometry:
    """The ``block`` sample: the whole cell as one bond region (tag ``BOND_TAG0``)."""
    occ = gmsh.model.occ
    s = occ.addRectangle(0.0, 0.0, 0.0, width, height)
    occ.synchronize()
    walls = _classify_boundary_curves(gmsh, width, height, 1e-5)
    curves: dict[int, list[int]] = {t: [] for t in (*WALL_TAGS.values(), INTERFACE_TAG,
                                                     FREE_TAG)}
    for c, t in walls.items():
        curves[t].append(c)
    if sorted(len(v) for k, v in curves.items() if k in WALL_TAGS.values()) != [1, 1, 1, 1]:
        raise RuntimeError("block geometry: could not identify the four walls")
    return Geometry(regions={BOND_TAG0: [s]}, curves=curves, bond_curves=[], bead_curves=[])


def _arc_pieces(a0: float, a1: float, max_span: float = 2 * math.pi / 3) -> list[float]:
    """Angles splitting the CCW arc a0 → a1 into pieces of at most ``max_span``."""
    span = a1 - a0
    n = max(1, math.ceil(span / max_span - 1e-12))
    return [a0 + span * k / n for k in range(n + 1)]


def build_packing_geo(gmsh, pk) -> Geometry:
    """The bead/bond sample built curve by curve with gmsh's built-in kernel.

    Every curve is computed analytically and shared by construction: the boundary
    of bead ``i`` is its circle split at the ends of its bond interfaces (the arcs
    ``φ ± asin(w/Ri)`` about each bond axis, shared with the bond) and at the ends
    of its wall cuts (the flat chord on the wall, ``±acos((R − c)/R)`` about the
    wall normal); a bond is bounded by its two interface arcs and its two side
    segments ``t = ±w``. No boolean operation is needed, so the geometry costs a
    fraction of a second at paper scale and carries no OpenCASCADE tolerance. It is
    the same shape as :func:`build_packing_occ` (checked by the tests).
    """
    geo = gmsh.model.geo
    W, H = pk.width, pk.height
    c_depth = pk.wall_cut
    n = pk.n_beads
    # Angular intervals per bead: (start, end, kind, ref); kind "bond" or "wall".
    intervals: list[list[tuple[float, float, str, int]]] = [[] for _ in range(n)]
    for j, ((a, b), w) in enumerate(zip(pk.pair, pk.halfwidth)):
        phi = math.atan2(pk.center[b, 1] - pk.center[a, 1], pk.center[b, 0] - pk.center[a, 0])
        ba = math.asin(w / pk.radius[a])
        bb = math.asin(w / pk.radius[b])
        intervals[a].append((phi - ba, phi + ba, "bond", j))
        intervals[b].append((phi + math.pi - bb, phi + math.pi + bb, "bond", j))
    normals = (-math.pi / 2, 0.0, math.pi / 2, math.pi)  # bottom, right, top, left
    for i in range(n):
        r = pk.radius[i]
        gamma = math.acos((r - c_depth) / r) if c_depth > 0 else 0.0
        for k in range(4):
            if pk.cut[i, k]:
                intervals[i].append((normals[k] - gamma, normals[k] + gamma, "wall", k))
    curves: dict[int, list[int]] = {t: [] for t in (*WALL_TAGS.values(), INTERFACE_TAG,
                                                     FREE_TAG)}
    bond_arc: dict[tuple[int, int], tuple[int, int, int]] = {}  # (bond, bead) → arc, p0, p1
    bead_loops: list[int] = []
    bead_curves: list[int] = []
    wall_tag_of = [WALL_TAGS[w] for w in ("bottom", "right", "top", "left")]
    for i in range(n):
        x, y = float(pk.center[i, 0]), float(pk.center[i, 1])
        r = float(pk.radius[i])
        ctr = geo.addPoint(x, y, 0.0)
        ivs = sorted(intervals[i], key=lambda t: t[0])
        if not ivs:
            ivs = []
        # Normalise to one turn starting at the first interval and check disjointness.
        if ivs:
            base = ivs[0][0]
            norm = []
            for a0, a1, kind, ref in ivs:
                off = (a0 - base) % (2 * math.pi)
                norm.append((base + off, base + off + (a1 - a0), kind, ref))
            ivs = sorted(norm, key=lambda t: t[0])
            for (_a0, a1, *_), (b0, *_r) in zip(ivs, ivs[1:] + [(ivs[0][0] + 2 * math.pi,)]):
                if b0 <= a1 + 1e-12:
                    raise RuntimeError(f"meshing: bead {i}: its bond/wall contacts overlap")

        def point(angle, kind=None, ref=None, x=x, y=y, r=r):
            px, py = x + r * math.cos(angle), y + r * math.sin(angle)
            if kind == "wall":  # put the chord ends exactly on the wall
                if ref == 0:
                    py = 0.0
                elif ref == 1:
                    px = W
                elif ref == 2:
                    py = H
                else:
                    px = 0.0
            return geo.addPoint(px, py, 0.0)

        loop: list[int] = []
        if not ivs:
            angles = _arc_pieces(0.0, 2 * math.pi)
            pts = [point(a) for a in angles[:-1]]
            pts.append(pts[0])
            for p0, p1 in itertools.pairwise(pts):
                c = geo.addCircleArc(p0, ctr, p1)
                loop.append(c)
                curves[FREE_TAG].append(c)
        else:
            ends = [(point(a0, kind, ref), point(a1, kind, ref)) for a0, a1, kind, ref in ivs]
            for k, (_a0, a1, kind, ref) in enumerate(ivs):
                p0, p1 = ends[k]
                if kind == "bond":
                    c = geo.addCircleArc(p0, ctr, p1)
                    bond_arc[(ref, i)] = (c, p0, p1)
                    curves[INTERFACE_TAG].append(c)
                else:
                    c = geo.addLine(p0, p1)
                    curves[wall_tag_of[ref]].append(c)
                loop.append(c)
                # Free arc to the next interval.
                nxt = ivs[(k + 1) % len(ivs)][0] + (2 * math.pi if k + 1 == len(ivs) else 0)
                angles = _arc_pieces(a1, nxt)
                q = [p1] + [point(a) for a in angles[1:-1]] + [ends[(k + 1) % len(ivs)][0]]
                for q0, q1 in itertools.pairwise(q):
                    c = geo.addCircleArc(q0, ctr, q1)
                    loop.append(c)
                    curves[FREE_TAG].append(c)
        bead_curves.extend(loop)
        bead_loops.append(geo.addCurveLoop(loop))
    regions: dict[int, list[int]] = {}
    bond_curves: list[int] = []
    for i in range(n):
        regions[1 + i] = [geo.addPlaneSurface([bead_loops[i]])]
    for j, (a, b) in enumerate(pk.pair):
        arc_a, a_minus, a_plus = bond_arc[(j, a)]   # CCW on a: from φ−βa to φ+βa
        arc_b, b_minus, b_plus = bond_arc[(j, b)]   # CCW on b: from φ+π−βb to φ+π+βb
        # CCW around the bond: A(−w) → B(−w) → (arc b backwards) → B(+w) → A(+w) → arc a back.
        l1 = geo.addLine(a_minus, b_plus)
        l2 = geo.addLine(b_minus, a_plus)
        curves[FREE_TAG].extend([l1, l2])
        loop = geo.addCurveLoop([l1, -arc_b, l2, -arc_a])
        regions[BOND_TAG0 + j] = [geo.addPlaneSurface([loop])]
        bond_curves.extend([l1, l2, arc_a, arc_b])
    geo.synchronize()
    return Geometry(regions=regions, curves=curves, bond_curves=sorted(bond_curves),
                    bead_curves=sorted(set(bead_curves)))


def build_packing_occ(gmsh, pk) -> Geometry:
    """The bead/bond sample of a :class:`~cemgran.packing.Packing` in gmsh (occ).

    Each bead is a disk, intersected with the cell when it is cut by a wall; each
    bond is the rectangle ``0 < s < d, |t| < w`` on its axis minus both disks (the
    analytic shape of :func:`cemgran.packing.bond_area`). One ``fragment`` of all
    beads and bonds makes the shared arcs conforming. Regions: bead ``i`` → ``1 + i``,
    bond ``j`` → ``BOND_TAG0 + j``; curves: walls 1-4 (flat cuts), 5 where a bead
    meets a bond, 6 elsewhere (free surface).
    """
    occ = gmsh.model.occ
    W, H = pk.width, pk.height
    box = occ.addRectangle(0.0, 0.0, 0.0, W, H)
    beads = []
    for i, ((x, y), r) in enumerate(zip(pk.center, pk.radius)):
        d = occ.addDisk(float(x), float(y), 0.0, float(r), float(r))
        if pk.cut[i].any():
            out, _ = occ.intersect([(2, d)], [(2, box)], removeObject=True, removeTool=False)
            if len(out) != 1:
                raise RuntimeError(f"meshing: cutting bead {i} by the walls gave {out}")
            d = out[0][1]
        beads.append(d)
    occ.remove([(2, box)], recursive=True)
    bonds = []
    for j, ((a, b), w) in enumerate(zip(pk.pair, pk.halfwidth)):
        ca, cb = pk.center[a], pk.center[b]
        dist = float(np.hypot(*(cb - ca)))
        ang = float(np.arctan2(cb[1] - ca[1], cb[0] - ca[0]))
        rect = occ.addRectangle(0.0, -float(w), 0.0, dist, 2 * float(w))
        occ.rotate([(2, rect)], 0, 0, 0, 0, 0, 1, ang)
        occ.translate([(2, rect)], float(ca[0]), float(ca[1]), 0)
        out, _ = occ.cut([(2, rect)], [(2, beads[a]), (2, beads[b])], removeObject=True,
                         removeTool=False)
        if len(out) != 1:
            raise RuntimeError(f"meshing: bond {j} (beads {a}, {b}) is not one piece "
                               f"after clipping by its beads: {out}")
        bonds.append(out[0][1])
    inputs = [(2, t) for t in beads] + [(2, t) for t in bonds]
    _out, out_map = occ.fragment(inputs, [])
    occ.synchronize()
    regions: dict[int, list[int]] = {}
    owner: dict[int, int] = {}
    n_beads = len(beads)
    for k, pieces in enumerate(out_map):
        tag = 1 + k if k < n_beads else BOND_TAG0 + (k - n_beads)
        for _dim, s in pieces:
            if s in owner:
                # A piece shared by two inputs means overlapping shapes.
                raise RuntimeError(f"meshing: regions {owner[s]} and {tag} overlap")
            owner[s] = tag
        regions[tag] = [s for _dim, s in pieces]
    empty = [t for t, v in regions.items() if not v]
    if empty:
        raise RuntimeError(f"meshing: regions {empty[:5]} vanished in the fragment")
    walls = _classify_boundary_curves(gmsh, W, H, 1e-5)
    curves: dict[int, list[int]] = {t: [] for t in (*WALL_TAGS.values(), INTERFACE_TAG,
                                                     FREE_TAG)}
    bond_curves, bead_curves = set(), set()
    for _dim, c in gmsh.model.getEntities(1):
        up, _down = gmsh.model.getAdjacencies(1, c)
        tags = [owner[s] for s in up if s in owner]
        if any(t >= BOND_TAG0 for t in tags):
            bond_curves.add(c)
        if any(t < BOND_TAG0 for t in tags):
            bead_curves.add(c)
        if c in walls:
            curves[walls[c]].append(c)
        elif len(tags) == 2:
            if (tags[0] >= BOND_TAG0) == (tags[1] >= BOND_TAG0):
                raise RuntimeError(f"meshing: regions {tags} touch along a curve")
            curves[INTERFACE_TAG].append(c)
        elif len(tags) == 1:
            curves[FREE_TAG].append(c)
        else:
            raise RuntimeError(f"meshing: curve {c} bounds regions {tags}")
    return Geometry(regions=regions, curves=curves, bond_curves=sorted(bond_curves),
                    bead_curves=sorted(bead_curves))


def _add_physical_groups(gmsh, geo: Geometry) -> None:
    for tag, surfaces in geo.regions.items():
        if surfaces:
            gmsh.model.addPhysicalGroup(2, surfaces, tag)
    for tag, curves in geo.curves.items():
        if curves:
            gmsh.model.addPhysicalGroup(1, curves, tag)


# ----------------------------------------------------------------------------- meshing


def _threshold(field, curves: list[int], h_min: float, h_max: float, dist: float,
               sampling: int) -> int:
    """A Distance + Threshold field: ``h_min`` on ``curves`` growing to ``h_max`` at ``dist``."""
    d = field.add("Distance")
    field.setNumbers(d, "CurvesList", curves)
    field.setNumber(d, "Sampling", sampling)
    t = field.add("Threshold")
    field.setNumber(t, "InField", d)
    field.setNumber(t, "SizeMin", h_min)
    field.setNumber(t, "SizeMax", h_max)
    field.setNumber(t, "DistMin", 0.0)
    field.setNumber(t, "DistMax", dist)
    return t


def _size_fields(gmsh, geo: Geometry, h_bond: float, h_periphery: float, h_far: float,
                 grading: float) -> None:
    """The mesh size: ``h_bond`` on the bonds' curves, ``h_periphery`` on the beads'
    free surfaces, both growing linearly to ``h_far`` over ``grading`` mm."""
    field = gmsh.model.mesh.field
    bond = sorted(set(geo.bond_curves))
    periph = sorted(set(geo.bead_curves) - set(bond))
    gmsh.option.setNumber("Mesh.MeshSizeMin", min(h_bond, h_periphery, h_far))
    gmsh.option.setNumber("Mesh.MeshSizeMax", h_far)
    parts = []
    # Distance sampling: about 4 samples per smallest element on a curve of ~0.3 mm.
    sampling = int(min(200, max(10, math.ceil(4 * 0.3 / h_bond))))
    if bond and h_bond < h_far:
        parts.append(_threshold(field, bond, h_bond, h_far, grading, sampling))
    if periph and h_periphery < h_far:
        parts.append(_threshold(field, periph, h_periphery, h_far, grading,
                                int(min(200, max(10, math.ceil(4 * 0.6 / h_periphery))))))
    if not parts:
        cst = field.add("MathEval")
        field.setString(cst, "F", repr(float(h_far)))
        field.setAsBackgroundMesh(cst)
        return
    if len(parts) == 1:
        field.setAsBackgroundMesh(parts[0])
        return
    m = field.add("Min")
    field.setNumbers(m, "FieldsList", parts)
    field.setAsBackgroundMesh(m)


def _curve_length(gmsh, c: int, n: int = 16) -> float:
    """Length of curve ``c`` from ``n`` points of its parametrisation (arcs < 120°)."""
    lo, hi = gmsh.model.getParametrizationBounds(1, c)
    t = np.linspace(lo[0], hi[0], n)
    xyz = np.asarray(gmsh.model.getValue(1, c, t)).reshape(-1, 3)
    seg = np.diff(xyz, axis=0)
    chord = float(np.sum(np.sqrt((seg**2).sum(1))))
    return chord


def _discretise_curves(gmsh, geo: Geometry, h_bond: float, h_other: float) -> int:
    """Fix the 1D mesh of every curve: ``h_bond`` on the bonds' curves, ``h_other``
    elsewhere (uniform spacing, at least one element per curve).

    Prescribing the curve nodes keeps gmsh from integrating the background field
    along thousands of curves, which cost ~30 s at paper scale for ~2 s of 2D work.
    Returns the number of curve nodes.
    """
    bond = set(geo.bond_curves)
    total = 0
    for _dim, c in gmsh.model.getEntities(1):
        h = h_bond if c in bond else h_other
        n = max(2, math.ceil(_curve_length(gmsh, c) / h - 1e-9) + 1)
        gmsh.model.mesh.setTransfiniteCurve(c, n)
        total += n
    return total


def _orient_ccw(gmsh) -> int:
    """Reverse the triangles of every surface whose mesh is clockwise; return how many."""
    reversed_ = 0
    for _dim, s in gmsh.model.getEntities(2):
        types, _etags, enodes = gmsh.model.mesh.getElements(2, s)
        for t, conn in zip(types, enodes):
            if t != 2 or len(conn) == 0:
                continue
            ntags, coords, _ = gmsh.model.mesh.getNodes(2, s, includeBoundary=True)
            xy = dict(zip(ntags.tolist(), coords.reshape(-1, 3)[:, :2]))
            tri = np.asarray(conn, dtype=np.int64).reshape(-1, 3)[:50]
            pts = np.array([[xy[int(v)] for v in row] for row in tri])
            a = 0.5 * ((pts[:, 1, 0] - pts[:, 0, 0]) * (pts[:, 2, 1] - pts[:, 0, 1])
                       - (pts[:, 2, 0] - pts[:, 0, 0]) * (pts[:, 1, 1] - pts[:, 0, 1]))
            if np.sum(a) < 0:
                gmsh.model.mesh.reverse([(2, s)])
                reversed_ += 1
    return reversed_


def _min_sicn(gmsh) -> float:
    """Minimum signed inverse condition number over all triangles (1 = equilateral)."""
    types, etags, _ = gmsh.model.mesh.getElements(2)
    worst = 1.0
    for t, tags in zip(types, etags):
        if t == 2 and len(tags):
            q = gmsh.model.mesh.getElementQualities(tags, "minSICN")
            worst = min(worst, float(np.min(q)))
    return worst


def mesh_geometry(gmsh, geo: Geometry, path: Path, h_bond: float, h_periphery: float,
                  h_far: float, grading: float) -> dict:
    """Mesh the current model and write it to ``path`` (MSH 2.2, CCW, physical only).

    Returns the part of the mesh report for this mesh.
    """
    t0 = time.perf_counter()
    gmsh.model.mesh.clear()
    for tag in gmsh.model.mesh.field.list():
        gmsh.model.mesh.field.remove(tag)
    # Sizes come from the fields only (extending the boundary sizes would make the
    # bead cores as fine as their peripheries).
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm", 6)  # Frontal-Delaunay: good quality in 2D
    gmsh.option.setNumber("Mesh.ElementOrder", 1)
    _size_fields(gmsh, geo, h_bond, h_periphery, h_far, grading)
    _discretise_curves(gmsh, geo, h_bond, min(h_periphery, h_far))
    gmsh.model.mesh.generate(2)
    n_reversed = _orient_ccw(gmsh)
    gmsh.option.setNumber("Mesh.MshFileVersion", 2.2)
    gmsh.option.setNumber("Mesh.Binary", 0)
    gmsh.option.setNumber("Mesh.SaveAll", 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.msh")
    gmsh.write(str(tmp))
    min_q = _min_sicn(gmsh)
    elapsed = time.perf_counter() - t0
    msh = read_msh(tmp)
    areas = msh.signed_areas()
    if np.any(areas <= 0):
        tmp.unlink()
        raise RuntimeError(f"{path}: {int(np.sum(areas <= 0))} triangles are not "
                           "counter-clockwise after reorientation")
    tmp.replace(path)
    return {"file": path.name, "triangles": len(msh.triangles),
            "nodes": len(msh.nodes), "edges": len(msh.edges),
            "min_sicn": min_q, "min_triangle_area_mm2": float(areas.min()),
            "surfaces_reversed": n_reversed, "mesh_time_s": round(elapsed, 3),
            "region_areas": msh.region_areas(), "curve_lengths": msh.edge_lengths(),
            "p2_nodes": int(len(msh.nodes) + _n_unique_edges(msh.triangles))}


def _n_unique_edges(triangles: np.ndarray) -> int:
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]],
                                triangles[:, [2, 0]]]), axis=1)
    return len(np.unique(e, axis=0))


# ----------------------------------------------------------------------------- stage


def labels(n_beads: int, n_bonds: int) -> dict:
    """The ``labels.json`` content for a sample of ``n_beads`` beads and ``n_bonds`` bonds."""
    return {"beads": [1 + i for i in range(n_beads)],
            "bonds": [BOND_TAG0 + j for j in range(n_bonds)],
            "walls": dict(WALL_TAGS), "interface": INTERFACE_TAG, "free": FREE_TAG,
            "bond_tag0": BOND_TAG0}


def _summarise_areas(mesh_rep: dict, bead_tags: list[int], bond_tags: list[int],
                     bead_exact: np.ndarray, bond_exact: np.ndarray) -> None:
    """Add bead/bond area totals and worst relative errors to one mesh's report."""
    ra = mesh_rep["region_areas"]
    bead_mesh = np.array([ra.get(t, 0.0) for t in bead_tags])
    bond_mesh = np.array([ra.get(t, 0.0) for t in bond_tags])
    rep = {"bead_area_mesh_mm2": float(bead_mesh.sum()),
           "bead_area_exact_mm2": float(np.sum(bead_exact)),
           "bond_area_mesh_mm2": float(bond_mesh.sum()),
           "bond_area_exact_mm2": float(np.sum(bond_exact))}
    if len(bead_tags):
        rep["bead_area_max_rel_error"] = float(np.max(np.abs(bead_mesh / bead_exact - 1)))
    if len(bond_tags):
        rep["bond_area_max_rel_error"] = float(np.max(np.abs(bond_mesh / bond_exact - 1)))
    mesh_rep.update(rep)
    # Per-region areas are long for a packing; keep them as compact lists in tag order.
    mesh_rep["region_areas"] = {"beads": bead_mesh.tolist(), "bonds": bond_mesh.tolist()}


def _option(value: float | None, section, key: str, default: float) -> float:
    if value is not None:
        out = float(value)
    else:
        out = float(getattr(section, key, default))
    if not out > 0:
        raise ValueError(f"mesh.{key} = {out!r} is invalid; allowed: > 0")
    return out


def mesh_stage(cfg, out_dir: str | Path, verbose: bool = False, kernel: str = "geo",
               threads: int = 1, periphery_factor: float | None = None,
               wave_bond_factor: float | None = None, wave_grading: float | None = None,
               figures: bool = True) -> dict:
    """Build both meshes of a run: ``DIR/mesh/{loading,wave}.msh``, labels and report.

    Parameters
    ----------
    cfg : RunConfig
        The run configuration (sections ``cell``, ``packing``, ``mesh``).
    out_dir : path-like
        The run directory; for ``packing.kind == "disks"`` it must hold ``packing.h5``
        (from :func:`cemgran.packing.pack_stage`); the ``block`` preset needs nothing.
    verbose : bool
        Let gmsh print its log.
    kernel : {"geo", "occ"}
        How the bead/bond geometry is built: analytic shared curves with gmsh's
        built-in kernel (default, fast) or OpenCASCADE disks and strips with one
        ``fragment`` (slower; a cross-check).
    threads : int
        gmsh threads for the 2D meshing of the surfaces.
    periphery_factor : float, optional
        Loading mesh: size on the beads' free surfaces = this × ``mesh.h_fine``
        (capped at ``mesh.h_coarse``); the bonds and their interfaces get ``h_fine``.
        Default: ``cfg.mesh.periphery_factor`` if the config has it, else 3.
    wave_bond_factor : float, optional
        Wave mesh: size on the bonds' curves = this × ``mesh.h_wave`` (a bond only
        ~10 µm thick meshed at ``h_wave`` would be slivers, and its area would be off
        by the chord error). Default: ``cfg.mesh.wave_bond_factor`` or 0.3.
    wave_grading : float, optional
        Wave mesh: the bond size grows back to ``h_wave`` over this × ``h_wave``.
        Default: ``cfg.mesh.wave_grading`` or 1.
    figures : bool
        Also draw ``DIR/figures/fig3_loading_mesh.png`` and ``fig8_wave_mesh.png``
        (a window of at most 4 × 2.5 mm in the middle of the cell, as Figures 3 and 8).

    Returns
    -------
    dict
        The mesh report (also written to ``DIR/mesh/report.json``): per mesh the
        element and node counts, the minimum SICN quality, the bead and bond areas
        of the mesh against the analytic areas.
    """
    out_dir = Path(out_dir)
    mesh_dir = out_dir / "mesh"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    W, H = cfg.cell.width, cfg.cell.height
    m = cfg.mesh
    t0 = time.perf_counter()
    report: dict = {"kind": cfg.packing.kind, "width_mm": W, "height_mm": H,
                    "h_fine_mm": m.h_fine, "h_coarse_mm": m.h_coarse,
                    "grading_distance_mm": m.grading_distance, "h_wave_mm": m.h_wave}
    if cfg.packing.kind == "block":
        bead_exact = np.zeros(0)
        bond_exact = np.array([W * H])
        n_beads, n_bonds = 0, 1

        def build(gmsh):
            return build_block(gmsh, W, H)
    else:
        from .packing import read_packing
        from .store import require_file

        pk = read_packing(require_file(out_dir / "packing.h5", "cemgran pack"))
        bead_exact, bond_exact = pk.bead_area, pk.area
        n_beads, n_bonds = len(pk.radius), len(pk.area)

        def build(gmsh):
            if kernel == "occ":
                return build_packing_occ(gmsh, pk)
            return build_packing_geo(gmsh, pk)

    lab = labels(n_beads, n_bonds)
    # Keyword, else a config key of that name (once the config has it), else default.
    periphery_factor = _option(periphery_factor, m, "periphery_factor", 3.0)
    wave_bond_factor = _option(wave_bond_factor, m, "wave_bond_factor", 0.3)
    wave_grading = _option(wave_grading, m, "wave_grading", 1.0)
    h_per = min(m.h_coarse, periphery_factor * m.h_fine)
    h_wb = min(m.h_wave, wave_bond_factor * m.h_wave)
    report["h_periphery_mm"] = h_per
    report["h_wave_bond_mm"] = h_wb
    if kernel not in ("geo", "occ"):
        raise ValueError(f"mesh_stage: kernel = {kernel!r}; allowed: 'geo' or 'occ'")
    with gmsh_session(verbose=verbose, threads=threads) as gmsh:
        tg = time.perf_counter()
        geo = build(gmsh)
        _add_physical_groups(gmsh, geo)
        report["geometry_time_s"] = round(time.perf_counter() - tg, 3)
        report["loading"] = mesh_geometry(gmsh, geo, mesh_dir / "loading.msh",
                                          m.h_fine, h_per, m.h_coarse, m.grading_distance)
        report["wave"] = mesh_geometry(gmsh, geo, mesh_dir / "wave.msh",
                                       h_wb, m.h_wave, m.h_wave, wave_grading * m.h_wave)
    for key in ("loading", "wave"):
        _summarise_areas(report[key], lab["beads"], lab["bonds"], bead_exact, bond_exact)
    if figures:
        from .figures.packing import plot_mesh

        tf = time.perf_counter()
        wx, wy = min(4.0, W), min(2.5, H)
        window = (W / 2 - wx / 2, W / 2 + wx / 2, H / 2 - wy / 2, H / 2 + wy / 2)
        for key, fig in (("loading", "fig3_loading_mesh.png"), ("wave", "fig8_wave_mesh.png")):
            rep = report[key]
            plot_mesh(mesh_dir / f"{key}.msh", out_dir / "figures" / fig, window=window,
                      title=f"{key} mesh (window): {rep['triangles']} triangles, "
                            f"{rep['nodes']} nodes, min SICN {rep['min_sicn']:.2f}")
        report["figure_time_s"] = round(time.perf_counter() - tf, 3)
    report["total_time_s"] = round(time.perf_counter() - t0, 3)
    atomic_write_text(mesh_dir / "labels.json", json.dumps(lab, indent=1) + "\n")
    atomic_write_text(mesh_dir / "report.json", json.dumps(report, indent=1) + "\n")
    lo, wv = report["loading"], report["wave"]
    print(f"mesh: loading {lo['triangles']} triangles / {lo['nodes']} nodes "
          f"(min SICN {lo['min_sicn']:.3f}), wave {wv['triangles']} triangles / "
          f"{wv['p2_nodes']} P2 nodes (min SICN {wv['min_sicn']:.3f}) "
          f"in {report['total_time_s']:.1f} s → {mesh_dir}")
    return report
