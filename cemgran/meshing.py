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

Geometry is built with gmsh's OpenCASCADE kernel: disks (cut flat by the walls they
touch, see :mod:`cemgran.packing`) and bond strips are fragmented together so that
the interfaces are shared curves, and the physical groups are assigned after the
fragment from the bounding boxes/centres of the resulting entities. Triangles are
checked counter-clockwise (signed area > 0) and reversed per surface if needed.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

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
    fails outside the main thread and would steal Ctrl-C from Python.
    """
    import gmsh

    with _GMSH_LOCK:
        try:
            gmsh.initialize(readConfigFiles=False, interruptible=False)
        except TypeError:  # older gmsh without the keyword
            gmsh.initialize(readConfigFiles=False)
        try:
            gmsh.option.setNumber("General.Terminal", 1 if verbose else 0)
            gmsh.option.setNumber("General.Verbosity", 5 if verbose else 1)
            gmsh.option.setNumber("General.NumThreads", threads)
            gmsh.option.setNumber("Mesh.MaxNumThreads2D", threads)
            gmsh.model.add("cemgran")
            yield gmsh
        finally:
            gmsh.finalize()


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
    element tag (the physical group) is returned as the element's tag.
    """
    path = Path(path)
    lines = path.read_text().split("\n")
    i = 0
    nodes = None
    node_index: dict[int, int] = {}
    tris, ttags, edges, etags = [], [], [], []
    fmt_ok = False
    while i < len(lines):
        head = lines[i].strip()
        if head == "$MeshFormat":
            version = lines[i + 1].split()[0]
            if not version.startswith("2."):
                raise ValueError(f"{path}: MSH version {version}, expected 2.2")
            if lines[i + 1].split()[1] != "0":
                raise ValueError(f"{path}: binary MSH is not supported")
            fmt_ok = True
            i += 2
        elif head == "$Nodes":
            n = int(lines[i + 1])
            block = np.array([lines[i + 2 + k].split() for k in range(n)], dtype=float)
            ids = block[:, 0].astype(np.int64)
            node_index = {int(t): k for k, t in enumerate(ids)}
            nodes = block[:, 1:3].copy()
            i += 2 + n
        elif head == "$Elements":
            n = int(lines[i + 1])
            for k in range(n):
                parts = lines[i + 2 + k].split()
                etype, ntags = int(parts[1]), int(parts[2])
                tag = int(parts[3]) if ntags > 0 else 0
                conn = [node_index[int(v)] for v in parts[3 + ntags:]]
                if etype == 2:
                    tris.append(conn)
                    ttags.append(tag)
                elif etype == 1:
                    edges.append(conn)
                    etags.append(tag)
            i += 2 + n
        else:
            i += 1
    if not fmt_ok or nodes is None:
        raise ValueError(f"{path}: not an MSH 2.2 mesh")
    return Msh(nodes=nodes,
               triangles=np.asarray(tris, dtype=np.int64).reshape(-1, 3),
               triangle_tags=np.asarray(ttags, dtype=np.int64),
               edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2),
               edge_tags=np.asarray(etags, dtype=np.int64))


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


def _add_physical_groups(gmsh, geo: Geometry) -> None:
    for tag, surfaces in geo.regions.items():
        if surfaces:
            gmsh.model.addPhysicalGroup(2, surfaces, tag)
    for tag, curves in geo.curves.items():
        if curves:
            gmsh.model.addPhysicalGroup(1, curves, tag)


# ----------------------------------------------------------------------------- meshing


def _size_fields(gmsh, geo: Geometry, h_fine: float, h_coarse: float,
                 grading: float) -> None:
    """Distance + Threshold: ``h_fine`` on bond and bead boundaries, ``h_coarse`` far."""
    field = gmsh.model.mesh.field
    curves = sorted(set(geo.bond_curves) | set(geo.bead_curves))
    if not curves or h_fine >= h_coarse:
        gmsh.option.setNumber("Mesh.MeshSizeMin", h_fine)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h_fine)
        return
    dist = field.add("Distance")
    field.setNumbers(dist, "CurvesList", curves)
    # Sampling of the curves: fine enough that the distance is smooth at h_fine.
    field.setNumber(dist, "Sampling", 40)
    thr = field.add("Threshold")
    field.setNumber(thr, "InField", dist)
    field.setNumber(thr, "SizeMin", h_fine)
    field.setNumber(thr, "SizeMax", h_coarse)
    field.setNumber(thr, "DistMin", 0.0)
    field.setNumber(thr, "DistMax", grading)
    field.setAsBackgroundMesh(thr)
    gmsh.option.setNumber("Mesh.MeshSizeMin", h_fine)
    gmsh.option.setNumber("Mesh.MeshSizeMax", h_coarse)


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


def mesh_geometry(gmsh, geo: Geometry, path: Path, h_fine: float, h_coarse: float,
                  grading: float) -> dict:
    """Mesh the current model and write it to ``path`` (MSH 2.2, CCW, physical only).

    Returns the part of the mesh report for this mesh.
    """
    t0 = time.perf_counter()
    gmsh.model.mesh.clear()
    gmsh.model.mesh.field.reset() if hasattr(gmsh.model.mesh.field, "reset") else None
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm", 6)  # Frontal-Delaunay: good quality in 2D
    gmsh.option.setNumber("Mesh.ElementOrder", 1)
    _size_fields(gmsh, geo, h_fine, h_coarse, grading)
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
    return {"file": path.name, "triangles": int(len(msh.triangles)),
            "nodes": int(len(msh.nodes)), "edges": int(len(msh.edges)),
            "min_sicn": min_q, "min_triangle_area_mm2": float(areas.min()),
            "surfaces_reversed": n_reversed, "mesh_time_s": round(elapsed, 3),
            "region_areas": msh.region_areas(), "curve_lengths": msh.edge_lengths(),
            "p2_nodes": int(len(msh.nodes) + _n_unique_edges(msh.triangles))}


def _n_unique_edges(triangles: np.ndarray) -> int:
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]],
                                triangles[:, [2, 0]]]), axis=1)
    return int(len(np.unique(e, axis=0)))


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


def mesh_stage(cfg, out_dir: str | Path, verbose: bool = False) -> dict:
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
            return build_packing(gmsh, pk)

    lab = labels(n_beads, n_bonds)
    with gmsh_session(verbose=verbose) as gmsh:
        tg = time.perf_counter()
        geo = build(gmsh)
        _add_physical_groups(gmsh, geo)
        report["geometry_time_s"] = round(time.perf_counter() - tg, 3)
        report["loading"] = mesh_geometry(gmsh, geo, mesh_dir / "loading.msh",
                                          m.h_fine, m.h_coarse, m.grading_distance)
        report["wave"] = mesh_geometry(gmsh, geo, mesh_dir / "wave.msh",
                                       m.h_wave, m.h_wave, m.grading_distance)
    for key in ("loading", "wave"):
        _summarise_areas(report[key], lab["beads"], lab["bonds"], bead_exact, bond_exact)
    report["total_time_s"] = round(time.perf_counter() - t0, 3)
    atomic_write_text(mesh_dir / "labels.json", json.dumps(lab, indent=1) + "\n")
    atomic_write_text(mesh_dir / "report.json", json.dumps(report, indent=1) + "\n")
    lo, wv = report["loading"], report["wave"]
    print(f"mesh: loading {lo['triangles']} triangles / {lo['nodes']} nodes "
          f"(min SICN {lo['min_sicn']:.3f}), wave {wv['triangles']} triangles / "
          f"{wv['p2_nodes']} P2 nodes (min SICN {wv['min_sicn']:.3f}) "
          f"in {report['total_time_s']:.1f} s → {mesh_dir}")
    return report


def build_packing(gmsh, pk) -> Geometry:  # replaced below once packing lands
    raise NotImplementedError("disk packings are meshed by build_packing (in progress)")


_ = math  # used by the packing geometry
