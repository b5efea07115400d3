"""gmsh meshes of the cemented sample, written as MSH 2.2 for FreeFEM's ``gmshload``
(coordinates times :data:`MESH_FILE_SCALE`, read back by ``ReadMeshAnyFormat``).

Two meshes per run, both conforming at every bead/bond interface:

``DIR/mesh/loading.msh``
    graded (Figure 3 of the paper): at least ``mesh.bond_elements_across`` elements
    across every bond's local thickness and at most ``mesh.h_fine`` in the bonds, the
    bead peripheries fine, growing to ``mesh.h_coarse`` in the bead cores.
``DIR/mesh/wave.msh``
    uniform, size ``mesh.h_wave`` (Figure 8), finer only in and near the bonds.

The mesh contract (gmsh physical groups = FreeFEM labels and regions):

* region of bead ``i`` (0-based) → tag ``1 + i``; bond ``j`` → ``BOND_TAG0 + j``
  (``region >= 100001`` ⇔ bond material); the ``block`` preset is one region
  ``100001`` covering the whole cell;
* curves: walls bottom 1, right 2, top 3, left 4 (the parts of the sample's boundary
  on each wall), 5 bead/bond interfaces, 6 the free surface facing the void.

Geometry: every curve is computed analytically and shared by construction — bead
circles split at the ends of their bond contact arcs and wall cuts, bonds bounded by
their two contact arcs and two meniscus arcs — so the interfaces are conforming without
any boolean operation (0.1 s at paper scale). gmsh meshes the curves and surfaces from
one size callback (:class:`SizeRule`). Triangles are checked counter-clockwise (signed
area > 0) and reversed per surface if needed; element quality is gmsh's minimum SICN.

Sizes (:class:`SizeRule`). Loading mesh: at least ``mesh.bond_elements_across``
elements across every bond's local thickness (so across its thinnest section, the gap
on its axis), at most ``mesh.h_fine`` in a bond, ``periphery_factor · h_fine`` on the
beads' free surfaces, growing into the beads at the rate
``(h_coarse − h_fine) / grading_distance`` up to ``mesh.h_coarse``. Wave mesh:
``mesh.h_wave`` except in and near the bonds, meshed at ``wave_bond_factor · h_wave``
and at least ``mesh.wave_bond_elements_across`` elements across (a 10-µm-thick bond
meshed at ``h_wave`` would be slivers), back to ``h_wave`` within ``wave_grading · h_wave``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .store import atomic_write_text

LOGGER = logging.getLogger(__name__)

BOND_TAG0 = 100001
WALL_TAGS = {"bottom": 1, "right": 2, "top": 3, "left": 4}
INTERFACE_TAG = 5
FREE_TAG = 6


def region_name(region: int) -> str:
    """A region as the report and the stop reasons name it: bead i (region i + 1), bond
    j (region BOND_TAG0 + j)."""
    return f"bond {region - BOND_TAG0}" if region >= BOND_TAG0 else f"bead {region - 1}"

MENISCUS_ARC = 0.5
"""A bond's meniscus has ``n_across`` elements (at least 2) per this arc (rad). The chords of the
concave menisci add their segments to the bond: meshed at ``mesh.h_fine`` alone (menisci
of radius 0.03-0.2 mm) they made the ``paper`` meshed bond area 2.3 % too large, at 0.25
rad an element (2 across) 1.0 % (270k triangles instead of 259k; 0.15 rad: 0.6 %, 300k).
Tied to ``n_across`` so that one setting refines both."""

MENISCUS_GRADING = 1.0
"""Growth of the size away from a meniscus into its bond: the meniscus spacing, finer than
the bond's, would otherwise meet much larger elements at once (min SICN 0.25 on a 2-µm
bond meshed at 12 elements across)."""

MESH_SMOOTHING = 5
"""Smoothing passes of gmsh after the 2D mesh (``Mesh.Smoothing``): 5 instead of gmsh's 1
raised the worst triangle of the ``paper`` loading mesh (seed 1, one flat triangle in a
bead core) from SICN 0.235 to 0.279, for about 20 % more meshing time."""

LC_INTEGRATION_PRECISION = 1e-3
"""gmsh's precision of the size integration along curves (see :func:`mesh_geometry`)."""

FREEFEM_MIN_TRIANGLE_AREA = 1e-8
"""The smallest triangle area FreeFEM's ``gmshload`` accepts in a gmsh mesh file, in the
file's unit: it stops the program (``bug : mes < 1e-8 !``, exit 1) on any smaller one. In mm,
a bond 0.25 µm thin meshed at 2 elements across has triangles of 6e-9 mm²; so the files are
written in units of mm / :data:`MESH_FILE_SCALE` (:func:`write_scaled_msh`)."""

MESH_FILE_SCALE = 2.0 ** 20
"""Factor the meshes' coordinates are written times, with a ``$CemgranScale`` section that
says so (as the FreeFEM programs write theirs, ``edp/mesh_file.idp``; their
``ReadMeshAnyFormat`` and :func:`read_msh` divide it back). It lowers FreeFEM's floor to
:data:`FREEFEM_MIN_TRIANGLE_AREA` / 2⁴⁰ = 9e-21 mm², a triangle 0.1 nm across; a power of
two keeps the multiplication and the division exact."""


class MeshTooFineError(ValueError):
    """A mesh has triangles below what FreeFEM reads (:data:`FREEFEM_MIN_TRIANGLE_AREA`)."""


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


def _node_block(lines: list[str], i: int) -> np.ndarray:
    """The ``$Nodes`` section starting at ``lines[i]``: rows (id, x, y, z), (n, 4)."""
    n = int(lines[i + 1])
    return np.array(" ".join(lines[i + 2:i + 2 + n]).split(), dtype=float).reshape(n, 4)


def write_scaled_msh(src: str | Path, dst: str | Path, scale: float = MESH_FILE_SCALE) -> None:
    """Copy gmsh's MSH 2.2 ASCII file ``src`` to ``dst`` with every node's coordinates
    times ``scale`` and a ``$CemgranScale`` section after the format's (where
    ``ReadMeshAnyFormat`` of ``edp/mesh_file.idp`` looks for it).

    The coordinates are written with 17 significant digits, so that ``dst`` divided by a
    power of two gives back the doubles of ``src`` exactly.
    """
    lines = Path(src).read_text().split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        head = lines[i].strip()
        out.append(lines[i])
        if head == "$EndMeshFormat":
            out += ["$CemgranScale", repr(float(scale)), "$EndCemgranScale"]
        elif head == "$CemgranScale":
            raise ValueError(f"{src}: already scaled")
        elif head == "$Nodes":
            block = _node_block(lines, i)
            n = len(block)
            out.append(str(n))
            out += [f"{int(k)} {x:.17g} {y:.17g} {z:.17g}" for k, x, y, z in
                    zip(block[:, 0], block[:, 1] * scale, block[:, 2] * scale,
                        block[:, 3] * scale)]
            i += 2 + n
            continue
        i += 1
    Path(dst).write_text("\n".join(out))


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
            block = _node_block(lines, i)
            n = len(block)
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
    owner : dict
        ``(dim, gmsh tag)`` → ``("bead", i)``, ``("bond", j)`` or ``("meniscus", j)``:
        the body a surface is, or the body whose size rule a curve follows (interfaces:
        their bond; a bond's free surfaces: ``"meniscus"``).
    """

    regions: dict[int, list[int]]
    curves: dict[int, list[int]]
    bond_curves: list[int]
    bead_curves: list[int]
    owner: dict[tuple[int, int], tuple[str, int]] = field(default_factory=dict)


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
    ``φ ± ψ`` about each bond axis, shared with the bond) and at the ends of its wall
    cuts (the flat chord on the wall, ``±acos((R − c)/R)`` about the wall normal); a
    bond is bounded by its two interface arcs and its two meniscus arcs (radius ρ,
    :meth:`cemgran.packing.Packing.bond_geometry`). No boolean operation is needed, so
    the geometry costs a fraction of a second at paper scale and carries no
    OpenCASCADE tolerance.
    """
    geo = gmsh.model.geo
    W, H = pk.width, pk.height
    c_depth = pk.wall_cut
    n = pk.n_beads
    # Angular intervals per bead: (start, end, kind, ref); kind "bond" or "wall".
    intervals: list[list[tuple[float, float, str, int]]] = [[] for _ in range(n)]
    shape = pk.bond_geometry()
    for j, (a, b) in enumerate(pk.pair):
        phi = float(shape["phi"][j])
        ba, bb = (float(v) for v in shape["psi"][j])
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
    bead_curve_owner: dict[int, int] = {}
    interface_curves: set[int] = set()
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
                    interface_curves.add(c)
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
        for c in loop:
            if c not in interface_curves:
                bead_curve_owner[c] = i
        bead_loops.append(geo.addCurveLoop(loop))
    regions: dict[int, list[int]] = {}
    bond_curves: list[int] = []
    for i in range(n):
        regions[1 + i] = [geo.addPlaneSurface([bead_loops[i]])]
    owner: dict[tuple[int, int], tuple[str, int]] = {}
    for i in range(n):
        owner[(2, regions[1 + i][0])] = ("bead", i)
    for c, i in bead_curve_owner.items():
        owner[(1, c)] = ("bead", i)
    for j, (a, b) in enumerate(pk.pair):
        arc_a, a_minus, a_plus = bond_arc[(j, a)]   # CCW on a: from φ−ψa to φ+ψa
        arc_b, b_minus, b_plus = bond_arc[(j, b)]   # CCW on b: from φ+π−ψb to φ+π+ψb
        # CCW around the bond: a(−) → b(−) on the lower meniscus, arc b backwards,
        # b(+) → a(+) on the upper meniscus, arc a backwards. The menisci are arcs of
        # radius ρ about centres outside the bond.
        cm = geo.addPoint(*(float(v) for v in shape["centre_minus"][j]), 0.0)
        cp = geo.addPoint(*(float(v) for v in shape["centre_plus"][j]), 0.0)
        l1 = geo.addCircleArc(a_minus, cm, b_plus)
        l2 = geo.addCircleArc(b_minus, cp, a_plus)
        curves[FREE_TAG].extend([l1, l2])
        loop = geo.addCurveLoop([l1, -arc_b, l2, -arc_a])
        regions[BOND_TAG0 + j] = [geo.addPlaneSurface([loop])]
        bond_curves.extend([l1, l2, arc_a, arc_b])
        for c in (arc_a, arc_b):
            owner[(1, c)] = ("bond", j)
        for c in (l1, l2):
            owner[(1, c)] = ("meniscus", j)
        owner[(2, regions[BOND_TAG0 + j][0])] = ("bond", j)
    geo.synchronize()
    return Geometry(regions=regions, curves=curves, bond_curves=sorted(bond_curves),
                    bead_curves=sorted(set(bead_curves)), owner=owner)


def _add_physical_groups(gmsh, geo: Geometry) -> None:
    for tag, surfaces in geo.regions.items():
        if surfaces:
            gmsh.model.addPhysicalGroup(2, surfaces, tag)
    for tag, curves in geo.curves.items():
        if curves:
            gmsh.model.addPhysicalGroup(1, curves, tag)


# ----------------------------------------------------------------------------- meshing


@dataclass(frozen=True)
class SizeRule:
    """The local mesh size of one mesh, mm.

    In bond ``j`` (beads a, b): ``h = min(h_bond, max(G, g_j) / n_across)`` with
    ``G(x) = dist(x, bead a) + dist(x, bead b)`` the thickness of the cement layer through
    ``x`` (the gap between the two bead surfaces, equal to the bond length ``g_j`` on
    the axis): every bond has at least ``n_across`` elements across its thinnest
    section, wherever it is, and thick parts are meshed at ``h_bond``.
    In bead ``i``: ``h = min(h_far, h_surface + slope·depth, H_j …)`` over the bonds j on
    the bead, ``H_j = min(h_bond, G_j / n_across) + slope·dist(x, contact arc j)``: the
    size inside a bead grows from what its bond needs at the contact arc, and from
    ``h_surface`` on its free surface, at the rate ``slope`` up to ``h_far``. Inside bead
    a, ``G_j`` is the distance to bead b, so the size also grows at ``1/n_across``
    away from a thin neck. Curves follow their bond (interfaces, menisci) or their bead;
    a meniscus arc (radius ρ, the sharpest curve of the sample) also has ``n_across``
    elements (at least 2) per :data:`MENISCUS_ARC` of arc.

    Attributes
    ----------
    h_bond : float
        Largest size in a bond, mm.
    n_across : float
        Elements across a bond's thinnest section.
    h_surface : float
        Size on the beads' free surfaces, mm.
    h_far : float
        Largest size, mm.
    slope : float
        Growth of the size with the distance into a bead (dimensionless).
    """

    h_bond: float
    n_across: float
    h_surface: float
    h_far: float
    slope: float


class _SizeField:
    """:class:`SizeRule` evaluated for gmsh's size callback (plain floats: gmsh calls it
    once per point, millions of times at paper scale)."""

    def __init__(self, pk, geo: Geometry, rule: SizeRule):
        self.rule = rule
        self.owner = geo.owner
        c, r = pk.center, pk.radius
        self.bead = [(float(x), float(y), float(rr)) for (x, y), rr in zip(c, r)]
        shape = pk.bond_geometry()
        gap = pk.length
        self.bond = []
        self.on_bead: list[list[tuple]] = [[] for _ in range(pk.n_beads)]
        for j, (a, b) in enumerate(pk.pair):
            ax, ay, ra = self.bead[a]
            bx, by, rb = self.bead[b]
            g = float(gap[j])
            rho = float(shape["rho"][j])
            h_men = MENISCUS_ARC / max(rule.n_across, 2.0) * rho
            centres = (tuple(float(v) for v in shape["centre_plus"][j]),
                       tuple(float(v) for v in shape["centre_minus"][j]))
            self.bond.append((ax, ay, ra, bx, by, rb, g, rho, h_men, centres))
            phi = float(shape["phi"][j])
            for me, other, ang, psi in ((a, b, phi, shape["psi"][j, 0]),
                                        (b, a, phi + math.pi, shape["psi"][j, 1])):
                mx, my, mr = self.bead[me]
                ends = [(mx + mr * math.cos(ang + s * psi), my + mr * math.sin(ang + s * psi))
                        for s in (-1.0, 1.0)]
                self.on_bead[me].append((*self.bead[other], g, ang, float(psi), ends))
        self.calls = 0

    def bond_size(self, j: int, x: float, y: float, on_meniscus: bool = False) -> float:
        rule = self.rule
        ax, ay, ra, bx, by, rb, g, rho, h_men, centres = self.bond[j]
        t = (max(math.hypot(x - ax, y - ay) - ra, 0.0)
             + max(math.hypot(x - bx, y - by) - rb, 0.0))
        h = min(rule.h_bond, max(t, g) / rule.n_across)
        if on_meniscus:
            return min(h, h_men)
        # grow from the meniscus spacing into the bond
        dm = min(math.hypot(x - cx, y - cy) for cx, cy in centres) - rho
        return min(h, h_men + MENISCUS_GRADING * max(dm, 0.0))

    def bead_size(self, i: int, x: float, y: float) -> float:
        rule = self.rule
        cx, cy, r = self.bead[i]
        rr = math.hypot(x - cx, y - cy)
        h = min(rule.h_far, rule.h_surface + rule.slope * max(r - rr, 0.0))
        ang = math.atan2(y - cy, x - cx)
        for ox, oy, orr, g, phi, psi, ends in self.on_bead[i]:
            t = max(math.hypot(x - ox, y - oy) - orr, 0.0) + max(rr - r, 0.0)
            base = min(rule.h_bond, max(t, g) / rule.n_across)
            if base >= h:
                continue
            dlt = (ang - phi + math.pi) % (2 * math.pi) - math.pi
            if abs(dlt) <= psi:
                dist = abs(r - rr)
            else:
                dist = min(math.hypot(x - ex, y - ey) for ex, ey in ends)
            h = min(h, base + rule.slope * dist)
        return h

    def __call__(self, dim: int, tag: int, x: float, y: float, z: float, lc: float) -> float:
        self.calls += 1
        kind, idx = self.owner.get((dim, tag), ("", -1))
        if kind == "bond":
            return self.bond_size(idx, x, y)
        if kind == "meniscus":
            return self.bond_size(idx, x, y, on_meniscus=True)
        if kind == "bead":
            return self.bead_size(idx, x, y)
        return min(lc, self.rule.h_far) if lc > 0 else self.rule.h_far


class _UniformSize:
    """The size callback of the ``block`` sample: one size everywhere."""

    def __init__(self, h: float):
        self.h = h
        self.calls = 0

    def __call__(self, dim: int, tag: int, x: float, y: float, z: float, lc: float) -> float:
        self.calls += 1
        return self.h


class _GuardedSize:
    """gmsh's size callback, made interruptible.

    An exception raised inside a ctypes callback cannot reach the caller: ctypes prints
    it and gmsh goes on meshing, so a Ctrl-C or a SIGTERM (which cemgran turns into
    SystemExit) arriving during the callback, where meshing spends its time, was lost and
    the mesher ran on for minutes. The first exception is kept, every later call returns
    the coarsest size so that gmsh finishes at once, and :func:`mesh_geometry` raises it
    when ``generate`` returns.
    """

    COARSEST = 1e22

    def __init__(self, size):
        self.size = size
        self.error: BaseException | None = None

    def __call__(self, dim: int, tag: int, x: float, y: float, z: float, lc: float) -> float:
        if self.error is None:
            try:
                return self.size(dim, tag, x, y, z, lc)
            except BaseException as exc:          # noqa: BLE001 -- re-raised after generate
                self.error = exc
        return self.COARSEST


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


def mesh_geometry(gmsh, geo: Geometry, path: Path, size) -> dict:
    """Mesh the current model with the size callback ``size`` and write it to ``path``
    (MSH 2.2, CCW, physical groups only).

    Returns the part of the mesh report for this mesh.
    """
    t0 = time.perf_counter()
    gmsh.model.mesh.clear()
    # Sizes come from the callback only (extending the boundary sizes would make the
    # bead cores as fine as their peripheries).
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm", 6)  # Frontal-Delaunay: good quality in 2D
    gmsh.option.setNumber("Mesh.Smoothing", MESH_SMOOTHING)
    gmsh.option.setNumber("Mesh.ElementOrder", 1)
    gmsh.option.setNumber("Mesh.MeshSizeMin", 0.0)
    gmsh.option.setNumber("Mesh.MeshSizeMax", 1e22)
    # The 1D mesher integrates the size along each curve; its default precision (1e-9)
    # made ~5000 callback calls a curve (1.6 M for the small sample, 95 % of the time),
    # 1e-3 about 300, for the same mesh (31 497 triangles against 31 487 there).
    gmsh.option.setNumber("Mesh.LcIntegrationPrecision", LC_INTEGRATION_PRECISION)
    guarded = _GuardedSize(size)
    gmsh.model.mesh.setSizeCallback(guarded)
    try:
        gmsh.model.mesh.generate(2)
    finally:
        gmsh.model.mesh.removeSizeCallback()
    if guarded.error is not None:
        gmsh.model.mesh.clear()
        raise guarded.error
    n_reversed = _orient_ccw(gmsh)
    gmsh.option.setNumber("Mesh.MshFileVersion", 2.2)
    gmsh.option.setNumber("Mesh.Binary", 0)
    gmsh.option.setNumber("Mesh.SaveAll", 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.msh")
    raw = path.with_name(f".{path.stem}.gmsh.msh")
    gmsh.write(str(raw))
    min_q = _min_sicn(gmsh)
    write_scaled_msh(raw, tmp, MESH_FILE_SCALE)
    raw.unlink()
    elapsed = time.perf_counter() - t0
    msh = read_msh(tmp)
    areas = msh.signed_areas()
    if np.any(areas <= 0):
        tmp.unlink()
        raise RuntimeError(f"{path}: {int(np.sum(areas <= 0))} triangles are not "
                           "counter-clockwise after reorientation")
    floor = FREEFEM_MIN_TRIANGLE_AREA / MESH_FILE_SCALE ** 2
    if areas.min() < floor:
        tmp.unlink()
        n_small = int(np.sum(areas < floor))
        raise MeshTooFineError(
            f"{path.name}: {n_small} triangles are smaller than the {floor:.2g} mm2 "
            f"FreeFEM's gmsh reader accepts (the smallest: {areas.min():.2g} mm2), in the "
            "thinnest bond sections; raise packing.g_min (the thinnest gap) or lower "
            "mesh.bond_elements_across")
    tmp.replace(path)
    return {"file": path.name, "triangles": len(msh.triangles),
            "nodes": len(msh.nodes), "edges": len(msh.edges),
            "min_sicn": min_q, "min_triangle_area_mm2": float(areas.min()),
            "surfaces_reversed": n_reversed, "mesh_time_s": round(elapsed, 3),
            "size_calls": int(size.calls),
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


def mesh_stage(cfg, out_dir: str | Path, verbose: bool = False, threads: int = 1,
               periphery_factor: float | None = None,
               wave_bond_factor: float | None = None,
               wave_grading: float | None = None) -> dict:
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
    threads : int
        gmsh threads for the 2D meshing of the surfaces.
    periphery_factor : float, optional
        Loading mesh: size on the beads' free surfaces = this × ``mesh.h_fine``
        (capped at ``mesh.h_coarse``); the bonds get at most ``h_fine`` (finer where
        thin, :class:`SizeRule`). Default: ``cfg.mesh.periphery_factor``, else 3.
    wave_bond_factor : float, optional
        Wave mesh: size on the bonds' curves = this × ``mesh.h_wave`` (a bond only
        ~10 µm thick meshed at ``h_wave`` would be slivers, and its area would be off
        by the chord error). Default: ``cfg.mesh.wave_bond_factor`` or 0.3.
    wave_grading : float, optional
        Wave mesh: the bond size grows back to ``h_wave`` over this × ``h_wave``.
        Default: ``cfg.mesh.wave_grading`` or 1.

    Returns
    -------
    dict
        The mesh report (also written to ``DIR/mesh/report.json``): per mesh the
        element and node counts, the P2 node count, the minimum SICN quality, the size
        rule used and the number of size evaluations, the bead and bond areas of the
        mesh against the analytic areas.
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
    with gmsh_session(verbose=verbose, threads=threads) as gmsh:
        tg = time.perf_counter()
        geo = build(gmsh)
        _add_physical_groups(gmsh, geo)
        report["geometry_time_s"] = round(time.perf_counter() - tg, 3)
        rules = {"loading": SizeRule(h_bond=m.h_fine, n_across=m.bond_elements_across,
                                     h_surface=h_per, h_far=m.h_coarse,
                                     slope=(m.h_coarse - m.h_fine) / m.grading_distance),
                 "wave": SizeRule(h_bond=h_wb, n_across=m.wave_bond_elements_across,
                                  h_surface=m.h_wave, h_far=m.h_wave,
                                  slope=(m.h_wave - h_wb) / (wave_grading * m.h_wave))}
        for key, rule in rules.items():
            size = (_UniformSize(rule.h_far) if cfg.packing.kind == "block"
                    else _SizeField(pk, geo, rule))
            report[key] = mesh_geometry(gmsh, geo, mesh_dir / f"{key}.msh", size)
            report[key]["size_rule"] = dataclasses.asdict(rule)
    for key in ("loading", "wave"):
        _summarise_areas(report[key], lab["beads"], lab["bonds"], bead_exact, bond_exact)
    report["total_time_s"] = round(time.perf_counter() - t0, 3)
    atomic_write_text(mesh_dir / "labels.json", json.dumps(lab, indent=1) + "\n")
    atomic_write_text(mesh_dir / "report.json", json.dumps(report, indent=1) + "\n")
    lo, wv = report["loading"], report["wave"]
    LOGGER.info(f"mesh: loading {lo['triangles']} triangles / {lo['nodes']} nodes "
          f"(min SICN {lo['min_sicn']:.3f}), wave {wv['triangles']} triangles / "
          f"{wv['p2_nodes']} P2 nodes (min SICN {wv['min_sicn']:.3f}) "
          f"in {report['total_time_s']:.1f} s → {mesh_dir}")
    return report
