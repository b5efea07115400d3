"""Meshes with fields as ParaView files: binary VTU of triangles and ``.pvd`` time series.

The loading stage writes its states with it (``loading/states.pvd``), the probe stage its
wave snapshots, ``cemgran export --format vtu`` both; it reads no run of its own, so every
stage may use it.

Field values on a mesh. The loading writes P1dc fields: three values per triangle, dof j
sitting next to vertex j (1 % inside, towards the centroid). A VTU holds them as

* cell data: the triangle's mean of its three dofs (the centroid value of the linear field);
* point data: at each vertex, the area-weighted mean over the triangles around it of their
  dof at that vertex (the field a P1 projection with lumped mass would give).

Stress is tension positive in every file (``cemgran.store.STRESS_SIGN``).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .store import atomic_write_text

__all__ = ["MeshFields", "read_pvd", "state_fields", "triangle_areas", "vertex_average",
           "von_mises", "write_loading_series", "write_mesh_vtu", "write_pvd",
           "write_snapshot_series", "write_state_vtu"]


# ----------------------------------------------------------------------------- mesh fields


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unsigned areas of the triangles, in the square of the vertices' unit (mm²)."""
    p = np.asarray(vertices, float)[np.asarray(triangles)]
    e1, e2 = p[:, 1, :2] - p[:, 0, :2], p[:, 2, :2] - p[:, 0, :2]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def vertex_average(triangles: np.ndarray, n_vertices: int, corner_values: np.ndarray,
                   areas: np.ndarray) -> np.ndarray:
    """Area-weighted mean at each vertex of per-corner values.

    Parameters
    ----------
    triangles : (nt, 3) int array
        Vertex indices of each triangle (0-based).
    n_vertices : int
    corner_values : (nt, 3, ...) or (nt,) array
        The value of triangle k at its corner j (a P1dc dof), or one value per triangle.
    areas : (nt,) array
        Triangle areas (the weights).

    Returns
    -------
    (n_vertices, ...) array
        NaN at a vertex no triangle uses.
    """
    tri = np.asarray(triangles, np.int64)
    vals = np.asarray(corner_values, float)
    if vals.shape[0] != len(tri):
        raise ValueError(f"{vals.shape[0]} rows of values for {len(tri)} triangles")
    if vals.ndim == 1 or vals.shape[1] != 3:
        vals = np.repeat(vals[:, None], 3, axis=1)
    tail = vals.shape[2:]
    w = np.repeat(np.asarray(areas, float), 3)          # the weight of every corner
    flat = vals.reshape(len(tri) * 3, -1)
    num = np.column_stack([np.bincount(tri.ravel(), weights=w * flat[:, k],
                                       minlength=n_vertices) for k in range(flat.shape[1])])
    den = np.bincount(tri.ravel(), weights=w, minlength=n_vertices)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / np.where(den > 0, den, np.nan)[:, None]
    return out.reshape((n_vertices, *tail))


@dataclass
class MeshFields:
    """A triangle mesh with cell and point data, as written to a VTU.

    Attributes
    ----------
    vertices : (nv, 2) array, mm
    triangles : (nt, 3) int array, 0-based
    cell_data : dict of (nt,) arrays
    point_data : dict of (nv,) arrays
    """

    vertices: np.ndarray
    triangles: np.ndarray
    cell_data: dict
    point_data: dict


def von_mises(s: np.ndarray) -> np.ndarray:
    """Standard von Mises stress √(3/2)|σᴰ| of (..., 4) arrays sxx, syy, sxy, szz (MPa)."""
    sxx, syy, sxy, szz = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    return np.sqrt(0.5 * ((sxx - syy) ** 2 + (syy - szz) ** 2 + (szz - sxx) ** 2)
                   + 3 * sxy ** 2)


def _stress_derived(s: np.ndarray) -> dict[str, np.ndarray]:
    """sxx, syy, sxy, szz, mean and von Mises stress of (..., 4) arrays (MPa)."""
    return {"sxx": s[..., 0], "syy": s[..., 1], "sxy": s[..., 2], "szz": s[..., 3],
            "mean_stress": (s[..., 0] + s[..., 1] + s[..., 3]) / 3,
            "von_mises": von_mises(s)}


def state_fields(vertices: np.ndarray, triangles: np.ndarray, region: np.ndarray,
                 damage: np.ndarray, eps_p: np.ndarray, stress: np.ndarray) -> MeshFields:
    """The fields of a loading state, as cell and point data (module docstring).

    Parameters
    ----------
    vertices : (nv, 2) array, mm
    triangles : (nt, 3) int array
    region : (nt,) int array
        Region tag (bead k + 1, bonds from 100001).
    damage, eps_p : (nt, 3) arrays
        P1dc damage d and equivalent plastic strain εᵖ (fractions).
    stress : (nt, 3, 4) array
        P1dc sxx, syy, sxy, szz, MPa, tension positive.

    Returns
    -------
    MeshFields
        Cell data ``region``, and for cells and points ``damage``, ``eps_p``, ``sxx``,
        ``syy``, ``sxy``, ``szz``, ``mean_stress`` (tr σ / 3) and ``von_mises``
        (√(3/2)|σᴰ|), MPa. The derived stresses of a cell or a vertex are those of its
        averaged components.
    """
    tri = np.asarray(triangles, np.int64)
    nt = len(tri)
    for name, a, shape in (("damage", damage, (nt, 3)), ("eps_p", eps_p, (nt, 3)),
                           ("stress", stress, (nt, 3, 4)), ("region", region, (nt,))):
        if np.shape(a) != shape:
            raise ValueError(f"{name} has shape {np.shape(a)}; expected {shape} for {nt} "
                             "triangles")
    v = np.asarray(vertices, float)[:, :2]
    areas = triangle_areas(v, tri)
    cell = {"region": np.asarray(region).astype(np.int32),
            "damage": np.asarray(damage, float).mean(axis=1),
            "eps_p": np.asarray(eps_p, float).mean(axis=1)}
    cell.update(_stress_derived(np.asarray(stress, float).mean(axis=1)))
    point = {"damage": vertex_average(tri, len(v), damage, areas),
             "eps_p": vertex_average(tri, len(v), eps_p, areas)}
    point.update(_stress_derived(vertex_average(tri, len(v), stress, areas)))
    return MeshFields(v, tri, cell, point)


def write_mesh_vtu(path: str | Path, fields: MeshFields) -> Path:
    """Write a binary (zlib-compressed) VTU of triangles with meshio, atomically."""
    import meshio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pts = np.column_stack([fields.vertices, np.zeros(len(fields.vertices))])
    mesh = meshio.Mesh(pts, [("triangle", np.asarray(fields.triangles, np.int64))],
                       point_data={k: np.asarray(a) for k, a in fields.point_data.items()},
                       cell_data={k: [np.asarray(a)] for k, a in fields.cell_data.items()})
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.vtu")
    try:
        meshio.write(tmp, mesh, file_format="vtu", binary=True)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_state_vtu(path: str | Path, vertices: np.ndarray, triangles: np.ndarray,
                    region: np.ndarray, damage: np.ndarray, eps_p: np.ndarray,
                    stress: np.ndarray) -> Path:
    """A loading state as a binary VTU (fields of :func:`state_fields`)."""
    return write_mesh_vtu(path, state_fields(vertices, triangles, region, damage, eps_p,
                                             stress))


# ----------------------------------------------------------------------------- series


def write_pvd(path: str | Path, entries: Iterable[tuple[float, str | Path]],
              time_unit: str = "") -> Path:
    """A ParaView ``.pvd`` collection: one ``DataSet`` per (time, file), in time order.

    Each file is written relative to the ``.pvd``'s directory, so the series survives a
    copy of the whole directory. ``time_unit`` is kept as an XML comment.
    """
    path = Path(path)
    base = path.parent.resolve()
    rows = sorted(entries, key=lambda e: float(e[0]))
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, f in rows:
        if not math.isfinite(float(t)):
            raise ValueError(f"time {t!r} of {f} is not finite")
        rel = os.path.relpath(Path(f).resolve(), base)
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0",
                      file=Path(rel).as_posix())
    ET.indent(root)
    note = f"<!-- time unit: {time_unit} -->\n" if time_unit else ""
    return atomic_write_text(path, '<?xml version="1.0"?>\n' + note
                             + ET.tostring(root, encoding="unicode") + "\n")


def read_pvd(path: str | Path) -> list[tuple[float, Path]]:
    """The (time, file) entries of a ``.pvd``, files resolved against its directory."""
    path = Path(path)
    root = ET.parse(path).getroot()
    if root.get("type") != "Collection":
        raise ValueError(f"{path}: a VTKFile of type {root.get('type')!r}, not a Collection")
    return [(float(ds.get("timestep")), path.parent / ds.get("file"))
            for ds in root.iter("DataSet")]


def write_loading_series(pvd: str | Path, states: Sequence[tuple[float, str | Path]]) -> Path:
    """The ``.pvd`` of the loading states: (strain as a fraction, state VTU) pairs."""
    return write_pvd(pvd, states, time_unit="macroscopic strain (fraction)")


def write_snapshot_series(out_dir: str | Path, snapshots: Sequence[tuple[float, np.ndarray]],
                          vertices: np.ndarray, triangles: np.ndarray, region: np.ndarray,
                          name: str = "snapshots", component: str = "yy") -> Path:
    """The wave snapshots of a probe as a ParaView series (time in µs).

    Parameters
    ----------
    out_dir : path-like
        Where ``<name>.pvd`` and ``<name>/snap_<k>.vtu`` are written.
    snapshots : list of (t_us, values)
        P0 stress (MPa, tension positive), one value per triangle of the wave mesh.
    vertices, triangles, region : arrays
        The wave mesh (``wave_mesh.msh`` beside the ``probe.h5``,
        :func:`cemgran.probing.read_freefem_mesh`): (nv, 2) mm, (nt, 3) 0-based, (nt,).
    component : str
        The stress component the snapshots hold: ``"yy"`` or ``"xx"`` (a P probe along y
        or x, its normal stress), ``"xy"`` (an S probe); the field is ``s<component>``.

    Returns
    -------
    Path
        The ``.pvd``.
    """
    if component not in ("xx", "yy", "xy"):
        raise ValueError(f"component = {component!r} is invalid; allowed: 'xx', 'yy', 'xy'")
    out_dir = Path(out_dir)
    xy, tri = np.asarray(vertices, float)[:, :2], np.asarray(triangles, np.int64)
    areas = triangle_areas(xy, tri)
    field = f"s{component}"
    entries = []
    for k, (t, vals) in enumerate(snapshots):
        vals = np.asarray(vals, float)
        if vals.shape != (len(tri),):
            raise ValueError(f"snapshot {k} (t = {t} us) has {vals.size} values for the "
                             f"{len(tri)} triangles of the wave mesh")
        mf = MeshFields(xy, tri, {"region": np.asarray(region).astype(np.int32), field: vals},
                        {field: vertex_average(tri, len(xy), vals, areas)})
        entries.append((float(t), write_mesh_vtu(out_dir / name / f"snap_{k}.vtu", mf)))
    return write_pvd(out_dir / f"{name}.pvd", entries, time_unit="us")
