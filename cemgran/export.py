"""The export stage: a run's results in the formats obspy, pyasdf and ParaView open directly.

``cemgran export RUN_DIR --format F`` reads a finished run (it takes no lock and changes
nothing but its output directory ``OUT/F/``, ``OUT`` being ``RUN_DIR/export/`` by default)
and writes there:

``mseed``
    ``<probe>.mseed`` per probe (``probes/<state>-<f>-<dir>``): its receivers' traces, or
    the summed trace, float64 samples on the **rescaled time base** of
    :func:`cemgran.traces.write_mseed_rescaled`: one file second is one real microsecond
    (25 MHz is written as 25 Hz). The sidecar ``<probe>.mseed.json`` records the scale and
    the exact rates; :func:`cemgran.traces.read_stream` puts them back.
``sac``
    ``<probe>/<trace id>.sac``, one file per trace (SAC holds one), same time base, the
    scale also in the SAC header (``user0`` = real seconds per file second, ``kuser0 =
    "TSCALE"``) and a sidecar ``<file>.json`` per file.
``asdf``
    ``<probe>.h5``, a real ASDF file (pyasdf) in real seconds and Hz, with the run's
    provenance as auxiliary data (:func:`cemgran.traces.write_asdf`).
``vtu``
    ``states.pvd``: the loading states as one ParaView time series (time = the state's
    macroscopic strain, a fraction), one binary ``states/<name>.vtu`` each
    (:func:`write_state_vtu`); and ``snapshots/<probe>.pvd`` for every probe that stored
    wave snapshots (time in µs, :func:`write_snapshot_series`).

Every export also writes ``OUT/F/export.json``: the files, the time base, the run's
``config.toml`` and the exporter's provenance. Stress is tension positive in every file
(``cemgran.store.STRESS_SIGN``).

Field values on a mesh. The loading writes P1dc fields: three values per triangle, dof j
sitting next to vertex j (1 % inside, towards the centroid). A VTU holds them as

* cell data: the triangle's mean of its three dofs (the centroid value of the linear field);
* point data: at each vertex, the area-weighted mean over the triangles around it of their
  dof at that vertex (the field a P1 projection with lumped mass would give).
"""

from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .store import STRESS_SIGN, atomic_write_text

__all__ = ["FORMATS", "RECEIVERS", "MeshFields", "export_run", "read_pvd", "state_fields",
           "triangle_areas", "vertex_average", "write_loading_series", "write_mesh_vtu",
           "write_pvd", "write_snapshot_series", "write_state_vtu"]

FORMATS = ("mseed", "sac", "asdf", "vtu")
RECEIVERS = ("all", "summed")
# One file second is one real microsecond on the MiniSEED and SAC time base.
TIME_SCALE = 1e-6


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


def _stress_derived(s: np.ndarray) -> dict[str, np.ndarray]:
    """sxx, syy, sxy, szz, mean and von Mises stress of (..., 4) arrays (MPa)."""
    from .loading import von_mises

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
                          mesh_file: str | Path, name: str = "snapshots",
                          direction: str = "y") -> Path:
    """The wave snapshots of a probe as a ParaView series (time in µs).

    Parameters
    ----------
    out_dir : path-like
        Where ``<name>.pvd`` and ``<name>/snap_<k>.vtu`` are written.
    snapshots : list of (t_us, values)
        P0 normal stress (MPa, tension positive), one value per triangle of ``mesh_file``.
    mesh_file : path-like
        The wave mesh (``wave_mesh.msh`` beside the ``probe.h5``).
    direction : str
        The probing axis: the field is named ``s<d><d>`` (``syy``).

    Returns
    -------
    Path
        The ``.pvd``.
    """
    from .probing import read_freefem_mesh

    out_dir = Path(out_dir)
    xy, tri, region = read_freefem_mesh(mesh_file)
    areas = triangle_areas(xy, tri)
    field = f"s{direction}{direction}"
    entries = []
    for k, (t, vals) in enumerate(snapshots):
        vals = np.asarray(vals, float)
        if vals.shape != (len(tri),):
            raise ValueError(f"snapshot {k} (t = {t} us) has {vals.size} values for the "
                             f"{len(tri)} triangles of {mesh_file}")
        mf = MeshFields(xy, tri, {"region": np.asarray(region).astype(np.int32), field: vals},
                        {field: vertex_average(tri, len(xy), vals, areas)})
        entries.append((float(t), write_mesh_vtu(out_dir / name / f"snap_{k}.vtu", mf)))
    return write_pvd(out_dir / f"{name}.pvd", entries, time_unit="us")


# ----------------------------------------------------------------------------- the stage


def _states_from_h5(loading_h5: Path, state: str | None) -> list[tuple[str, float, dict]]:
    import h5py

    with h5py.File(loading_h5, "r") as f:
        sg = f.get("states")
        names = sorted(sg) if sg is not None else []
        if state is not None:
            if state not in names:
                raise ValueError(f"state = {state!r} is not in {loading_h5}; stored: {names}")
            names = [state]
        out = []    # states/<name>/stress is tension positive in files of every version
        for n in names:
            g = sg[n]
            arrays = {k: g[k][()] for k in ("vertices", "triangles", "region", "damage",
                                            "eps_p", "stress")}
            out.append((n, float(g.attrs["strain"]), arrays))
    return sorted(out, key=lambda r: r[1])


def _export_vtu(run_dir: Path, out: Path, state: str | None, probes: list[dict]) -> list[Path]:
    written: list[Path] = []
    loading_h5 = run_dir / "loading.h5"
    if loading_h5.is_file():
        series = []
        for name, strain, a in _states_from_h5(loading_h5, state):
            p = write_state_vtu(out / "states" / f"{name}.vtu", a["vertices"], a["triangles"],
                                a["region"], a["damage"], a["eps_p"], a["stress"])
            series.append((strain, p))
            written.append(p)
        if series:
            written.append(write_loading_series(out / "states.pvd", series))
    from .probing import read_probe

    for pr in probes:
        data = read_probe(pr["path"])
        mesh = Path(pr["path"]).parent / "wave_mesh.msh"
        if data.get("snapshots") and mesh.is_file():
            written.append(write_snapshot_series(
                out / "snapshots", data["snapshots"], mesh, name=Path(pr["path"]).parent.name,
                direction=pr["direction"]))
    return written


def _export_traces(fmt: str, out: Path, probes: list[dict], receivers: str) -> list[Path]:
    from obspy import Stream

    from . import traces

    written: list[Path] = []
    for pr in probes:
        name = Path(pr["path"]).parent.name
        st = (Stream([traces.summed_trace(pr["path"])]) if receivers == "summed"
              else traces.probe_to_stream(pr["path"]))
        if fmt == "mseed":
            written.append(traces.write_mseed_rescaled(st, out / f"{name}.mseed", TIME_SCALE))
        elif fmt == "sac":
            written += traces.write_sac_rescaled(st, out / name, TIME_SCALE)
        else:
            from .probing import read_probe

            prov = {k: str(v) for k, v in read_probe(pr["path"])["attrs"].items()}
            written.append(traces.write_asdf(st, out / f"{name}.h5", prov))
    return written


def export_run(run_dir: str | Path, fmt: str, state: str | None = None,
               receivers: str | None = None, out: str | Path | None = None) -> list[Path]:
    """Export a run's probes or loading states (module docstring); returns the files.

    Parameters
    ----------
    run_dir : path-like
        A cemgran run directory (with its ``config.toml``).
    fmt : {"mseed", "sac", "asdf", "vtu"}
    state : str, optional
        Only this state (``initial``, ``e0.0040``...); default all.
    receivers : {"all", "summed"}, optional
        The traces of a probe: every receiver, or the summed trace (the large transducer).
        Default ``"all"``; not for ``vtu``.
    out : path-like, optional
        Output directory; default ``RUN_DIR/export``.

    Raises
    ------
    cemgran.rundir.RunDirError
        ``run_dir`` is not a run (nothing is created).
    ValueError
        A bad format, receivers or state, or nothing to export.
    """
    from .measure import discover_probes
    from .rundir import require_run
    from .store import provenance

    run_dir = Path(run_dir)
    require_run(run_dir)
    if fmt not in FORMATS:
        raise ValueError(f"format = {fmt!r} is invalid; allowed: {', '.join(FORMATS)}")
    if fmt == "vtu" and receivers is not None:
        raise ValueError(f"receivers = {receivers!r} does not apply to the vtu format (it "
                         "exports meshes, not traces)")
    receivers = receivers or "all"
    if receivers not in RECEIVERS:
        raise ValueError(f"receivers = {receivers!r} is invalid; allowed: "
                         f"{', '.join(RECEIVERS)}")
    probes = [p for p in discover_probes(run_dir) if state is None or p["state"] == state]
    if fmt != "vtu" and not probes:
        what = f"of state {state!r} " if state is not None else ""
        raise ValueError(f"{run_dir} holds no probe {what}to export (probes/*/probe.h5): run "
                         "`cemgran probe` first")
    out = (Path(out) if out is not None else run_dir / "export") / fmt
    if fmt == "vtu":
        files = _export_vtu(run_dir, out, state, probes)
        if not files:
            raise ValueError(f"{run_dir} holds no loading state to export (loading.h5): run "
                             "`cemgran load` first")
    else:
        files = _export_traces(fmt, out, probes, receivers)
    config = (run_dir / "config.toml").read_text()
    manifest = {
        "run_dir": str(run_dir.resolve()), "format": fmt, "state": state,
        "receivers": receivers if fmt != "vtu" else None,
        "files": [os.path.relpath(p, out) for p in files],
        "stress_sign": STRESS_SIGN,
        "time_base": {"mseed": "rescaled: one file second = one real microsecond "
                               f"(time_scale {TIME_SCALE:g} s per file second); sidecar "
                               "<file>.json", "sac": "rescaled as mseed; SAC user0 = "
                               "time_scale, kuser0 = TSCALE; sidecar <file>.json",
                      "asdf": "real seconds and Hz",
                      "vtu": "states.pvd: macroscopic strain (fraction); snapshots/*.pvd: "
                             "microseconds"}[fmt],
        "config_toml": config, "exported_by": provenance()}
    atomic_write_text(out / "export.json", json.dumps(manifest, indent=1, default=str))
    return files
