"""Elastic wave probing of a stored state (section 3 of the paper, x/y probing of section 4).

A state of the sample (the undamaged initial mesh, or a deformed, damaged snapshot of the
loading stage) is re-meshed at the uniform size ``mesh.h_wave`` (bonds refined to
0.3 h_wave, as the gmsh wave mesh), given the linear elastic properties

    ρ* = ρ_g, λ* = λ_g, μ* = μ_g                  in the grains,
    ρ* = ρ_b, λ* = (1−d)λ_b, μ* = (1−d)μ_b        in the bonds,

and probed by a single-sine normal traction pulse σ(t) = A sin(2πft), 0 ≤ t ≤ 1/f, on the
emitting wall (``y``: top, label 3; ``x``: left, label 4). The opposite wall is rigid and
frictionless (normal displacement 0) and the normal stress on it (σ_yy, resp. σ_xx) is
recorded at ``probe.n_receivers`` points; the lateral walls are frictionless. Time stepping is
implicit Newmark (β = 1/4, γ = 1/2) with the matrix M + β dt² K factorised once
(``templates/wave.edp.j2``, ``edp/newmark.idp``).

Walls. Each wall is a plane at the state's wall position (:func:`state_walls`: the cell,
with the moving wall where the loading's strain put it). Its contact segments are its
original flats (mesh labels 1-4, held on the plane by the loading) and every free-surface
edge (label 6) that touches the plane at that state: a bead or a bond the loading's
penalty contact pressed onto the wall lies slightly past it (0.36 µm seen on a paper
state), and one within :data:`WALL_CONTACT_TOL_MM` of it is taken as touching. An edge
touches when both its ends are within the tolerance or past the plane, or one end is that
is not the end of a flat (``templates/wave.edp.j2``, "wall contacts"). Contact segments of
the emitting wall carry the source, those of the receiving wall are clamped and carry the
receivers, those of the lateral walls are frictionless. A receiver over a contact segment
sits on it, at the point whose projection on the plane is its position, so it records
whatever the contact's penetration; one over a void records zero (region 0) and is left
out of the summed trace. A probe whose receivers record no signal is an error
(:class:`NoSignalError`, :func:`check_signal`), not a velocity.

Polarisation (``probe.polarisations``). The P probe above is the paper's. An S probe
applies the same pulse as a tangential traction on the same contact segments (σ_xy = σ(t)
on the emitting wall), holds both displacement components on the receiving wall (rigid,
no slip, so that it carries σ_xy) and the displacement along the probing axis on the
lateral walls (the normal one free), and records σ_xy = μ(∂_y u_x + ∂_x u_y) at the same
receivers. In a homogeneous block a plane shear wave satisfies all of these exactly, so it
travels at √(μ/ρ) (``docs/shear-waves.md``).

Sign convention: continuum mechanics, tension positive. The source is the applied normal
stress σ_nn (S: σ_xy) on the emitting wall; with A > 0 its first lobe is positive, and the
direct wave arrives on the rigid receiving wall with the same polarity and twice the
amplitude.

Output: ``DIR/probes/<state>-<f>-<dir>/probe.h5`` for a P probe,
``DIR/probes/<state>-<f>-<dir>-S/probe.h5`` for an S probe (see :func:`probe_stage`).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import resource
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .config import MESH_SOURCES, ConfigError, Material, RunConfig, state_name
from .freefem import EDP_DIR, TEMPLATE_DIR, included_libraries, render, run
from .store import STRESS_SIGN, atomic_h5, attach_axes, provenance, require_file, set_units

BOND_TAG0 = 100001
WALL_LABELS = {"bottom": 1, "right": 2, "top": 3, "left": 4}
# direction → (emitting wall, receiving wall, lateral walls)
DIRECTION_LABELS = {"y": (3, 1, (2, 4)), "x": (4, 2, (1, 3))}
# "P": normal pulse, σ_nn recorded (the paper's); "S": tangential pulse, σ_xy recorded.
POLARISATIONS = ("P", "S")
# Suffix of an S probe's directory: a P probe keeps the paper's name <state>-<f>-<dir>.
SHEAR_TAG = "-S"
STEPS_PER_PERIOD = 40          # auto dt = 1/(40 f)
# Element size in the bonds of a re-meshed state, relative to mesh.h_wave: the value of
# cfg.mesh.wave_bond_factor when that key exists (the gmsh wave mesh uses the same factor).
WAVE_BOND_FACTOR = 0.3
TRANSITS = 3                   # auto duration = 3 transits at the slowest speed + the pulse
MAX_SNAPSHOTS = 20

Progress = Callable[[dict], None]

# A free surface within this distance of a wall's plane touches the wall, mm. 0.1 µm is
# below anything the wave mesh resolves (1/800 of h_wave = 0.08 mm, 1/300 of the loading's
# h_fine = 0.03 mm) and twice the loading's penalty penetration under a 100 MPa contact
# pressure on the paper mesh (penalty E_beads / h_fine: 0.05 µm), so a gap this small
# is one the loading itself cannot tell from a contact. Material past the plane (the
# penalty's own penetration, whatever its depth) always touches.
WALL_CONTACT_TOL_MM = 1e-4
# Below this ratio of the energy of the mean receiver trace to the source's, ∫ m² dt /
# ∫ σ² dt, a probe has recorded no signal. On a rigid wall a direct wave gives about 4
# (twice the amplitude) per arrival; receivers that no elastic path from the source
# reaches record exactly zero, or round-off (1e-30 and below).
NO_SIGNAL_ENERGY_FRACTION = 1e-6
WALL_NAMES = {1: "bottom", 2: "right", 3: "top", 4: "left"}


class NoSignalError(RuntimeError):
    """A probe whose receivers recorded no signal: no velocity can be measured from it."""


@dataclass(frozen=True)
class WallPlanes:
    """Positions of the four walls of a state, mm: x = ``left``, ``right``; y = ``bottom``,
    ``top``."""

    left: float
    right: float
    bottom: float
    top: float

    @classmethod
    def of_state(cls, cfg: RunConfig, strain: float) -> WallPlanes:
        """The cell (0, width) × (0, height) with the moving wall (top for a loading along
        y, right along x) moved by ``strain`` times the cell's length along the axis, as
        the loading moves it."""
        w, h = cfg.cell.width, cfg.cell.height
        if cfg.loading.axis == "y":
            return cls(0.0, w, 0.0, h * (1 - strain))
        return cls(0.0, w * (1 - strain), 0.0, h)

    def as_tuple(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top), the order of the wave program's ``walls``."""
        return (self.left, self.right, self.bottom, self.top)


# ----------------------------------------------------------------------------- numerics


def pulse(t: np.ndarray, frequency_MHz: float, amplitude_MPa: float = 1.0) -> np.ndarray:
    """The single-sine overstress pulse A sin(2πft) on 0 ≤ t ≤ 1/f, zero elsewhere (MPa)."""
    t = np.asarray(t, dtype=float)
    on = (t >= 0) & (t <= 1.0 / frequency_MHz)
    return np.where(on, amplitude_MPa * np.sin(2 * np.pi * frequency_MHz * t), 0.0)


def auto_dt(frequency_MHz: float) -> float:
    """Default time step 1/(40 f), µs: 40 steps per period keeps Newmark's period error ≈ 0.2 %."""
    return 1.0 / (STEPS_PER_PERIOD * frequency_MHz)


def auto_duration(thickness_mm: float, slowest_speed: float, frequency_MHz: float) -> float:
    """Default record length: 3 transits at ``slowest_speed`` (mm/µs; the slowest P speed of
    the phases for a P probe, the slowest S speed for an S probe) plus the pulse, µs."""
    return TRANSITS * thickness_mm / slowest_speed + 1.0 / frequency_MHz


@dataclass(frozen=True)
class WaveMaterials:
    """Elastic properties of the two phases, MPa and kg/m³ (bond values undamaged)."""

    rho_grain: float
    lambda_grain: float
    mu_grain: float
    rho_bond: float
    lambda_bond: float
    mu_bond: float

    @classmethod
    def from_config(cls, cfg: RunConfig) -> WaveMaterials:
        """Glass beads and cement bonds of the configuration (Table 1)."""
        return cls.of(cfg.beads, cfg.bonds)

    @classmethod
    def of(cls, grain: Material, bond: Material) -> WaveMaterials:
        """From two :class:`cemgran.config.Material` objects."""
        return cls(grain.rho, grain.lame_lambda, grain.lame_mu,
                   bond.rho, bond.lame_lambda, bond.lame_mu)

    @classmethod
    def uniform(cls, material: Material) -> WaveMaterials:
        """One material in both phases (e.g. a glass block for verification)."""
        return cls.of(material, material)

    @property
    def cp_grain(self) -> float:
        """P speed of the grains, mm/µs."""
        return math.sqrt((self.lambda_grain + 2 * self.mu_grain) / self.rho_grain)

    @property
    def cp_bond(self) -> float:
        """P speed of the undamaged bonds, mm/µs."""
        return math.sqrt((self.lambda_bond + 2 * self.mu_bond) / self.rho_bond)

    @property
    def cs_grain(self) -> float:
        """S speed of the grains, √(μ/ρ), mm/µs."""
        return math.sqrt(self.mu_grain / self.rho_grain)

    @property
    def cs_bond(self) -> float:
        """S speed of the undamaged bonds, √(μ/ρ), mm/µs."""
        return math.sqrt(self.mu_bond / self.rho_bond)

    def slowest(self, polarisation: str = "P") -> float:
        """The slowest speed of the two phases for ``polarisation`` (``"P"`` or ``"S"``),
        mm/µs: what the automatic record length is made of."""
        if polarisation == "S":
            return min(self.cs_grain, self.cs_bond)
        return min(self.cp_grain, self.cp_bond)


@dataclass
class WaveResult:
    """What one FreeFEM wave run returns (arrays in MPa, µs, mm).

    Attributes
    ----------
    time : (nt,) array
        Sample times, µs (t = 0 is the start of the pulse).
    source : (nt,) array
        Applied stress on the emitting wall, MPa: σ_nn of a P probe, σ_xy of an S probe.
    traces : (n_receivers, nt) array
        Stress at the receivers, MPa: σ_nn of a P probe, σ_xy of an S probe.
    receiver_position : (n_receivers,) array
        Position along the receiving wall from its lower/left end, mm.
    receiver_xy : (n_receivers, 2) array
        Coordinates of the receivers, mm.
    receiver_region : (n_receivers,) int array
        Region tag under each receiver (0 where it falls in a void).
    receiver_offset : (n_receivers,) array
        Distance of each receiver from the receiving wall's plane, mm (> 0 inside the
        cell, < 0 on material past it; 0 over a void).
    summary : dict
        Sizes and timings written by the program (``ndof``, ``factor_s``, ``solve_s``,
        ``step_s``, ``thickness_mm``, ...).
    energy : (n, 2) array or None
        Time and discrete energy 1/2 v'Mv + 1/2 u'Ku (MPa mm²) when requested.
    snapshots : list of (t, values)
        P0 fields of the recorded stress component (one value per triangle of the wave
        mesh).
    work_dir : Path
        The directory of the run (program, inputs, raw outputs).
    program_sha256 : str
        Hash of the rendered program and its libraries.
    """

    time: np.ndarray
    source: np.ndarray
    traces: np.ndarray
    receiver_position: np.ndarray
    receiver_xy: np.ndarray
    receiver_region: np.ndarray
    summary: dict
    energy: np.ndarray | None
    snapshots: list = field(default_factory=list)
    receiver_offset: np.ndarray | None = None
    work_dir: Path | None = None
    program_sha256: str = ""

    @property
    def receiver_bead(self) -> np.ndarray:
        """Bead index (0-based, tag − 1) under each receiver; −1 on bonds and voids."""
        return receiver_bead(self.receiver_region)

    @property
    def polarisation(self) -> str:
        """``"P"`` or ``"S"``, as the program wrote it (``"P"`` for an older program)."""
        return str(self.summary.get("polarisation", "P"))


def receiver_bead(region: np.ndarray, bond_tag0: int = BOND_TAG0) -> np.ndarray:
    """Bead index (region tag − 1) under each receiver; −1 on a bond or in a void."""
    region = np.asarray(region, dtype=np.int64)
    return np.where((region >= 1) & (region < bond_tag0), region - 1, -1)


def summed_trace(traces: np.ndarray, receiver_region: np.ndarray | None = None) -> np.ndarray:
    """Sum of the traces of the receivers that touch the sample (Figure 10b).

    The sum is what a transducer covering the whole reception wall records: the coherent
    arrivals add up, the position-dependent coda tends to cancel. Receivers in a void
    (region 0) record zero and are left out (it does not change the sum).
    """
    traces = np.asarray(traces, dtype=float)
    if receiver_region is None:
        return traces.sum(axis=0)
    return traces[np.asarray(receiver_region) > 0].sum(axis=0)


def coherent_fraction(traces: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Share of the trace energy that is coherent along the reception wall.

    ``(mean_i x_i)² / mean_i x_i²`` summed over the time samples ``mask``: 1 for a plane
    front (every receiver records the same signal), about 1/n for n independent signals.
    A coda of multiply scattered waves depends on the position and scores low; the
    reverberations of a coherent wave score high (section 3.3: the summed trace "enhances
    the coherent arrivals" while the codas "tend to cancel").

    Parameters
    ----------
    traces : (n, nt) array
        Traces of the receivers that touch the sample.
    mask : (nt,) bool array, optional
        Time samples to use (default: all).
    """
    x = np.asarray(traces, dtype=float)
    if mask is not None:
        x = x[:, np.asarray(mask, dtype=bool)]
    total = float(np.mean(x ** 2))
    if total == 0:
        raise ValueError("coherent_fraction: the traces are zero on the selected samples")
    return float(np.mean(x.mean(axis=0) ** 2) / total)


def bead_gathers(receiver_bead: np.ndarray) -> dict[int, np.ndarray]:
    """Receiver indices grouped by the bead they sit on (Figure 10a), in wall order."""
    receiver_bead = np.asarray(receiver_bead)
    out: dict[int, np.ndarray] = {}
    for b in np.unique(receiver_bead[receiver_bead >= 0]):
        out[int(b)] = np.flatnonzero(receiver_bead == b)
    return dict(sorted(out.items(), key=lambda kv: kv[1][0]))


def mesh_file_format(path: str | Path) -> str:
    """``"gmsh"`` for an MSH 2.2 file, ``"freefem"`` for a ``savemesh`` file.

    The loading and wave programs write every mesh in MSH 2.2 (``edp/mesh_file.idp``:
    ``savemesh`` goes through bamg, which refuses some loaded meshes and drops triangles
    of others); runs made before that hold ``savemesh`` files.
    """
    with Path(path).open() as fh:
        return "gmsh" if fh.readline().startswith("$MeshFormat") else "freefem"


def snapshot_component(direction: str, polarisation: str = "P") -> str:
    """The stress component a probe's snapshots hold: the normal stress along its axis
    (``"yy"``, ``"xx"``) for a P probe, ``"xy"`` for an S probe."""
    return "xy" if polarisation == "S" else 2 * direction


def read_freefem_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A FreeFEM mesh file: vertices (nv, 2), triangles (nt, 3; 0-based), regions.

    MSH 2.2 (the loading and wave programs) or ``savemesh`` (older runs); see
    :func:`mesh_file_format`.
    """
    if mesh_file_format(path) == "gmsh":
        from .meshing import read_msh

        m = read_msh(path)
        return m.nodes[:, :2], m.triangles, m.triangle_tags
    lines = Path(path).read_text().splitlines()
    nv, nt, _nbe = (int(v) for v in lines[0].split())
    xy = np.array([ln.split()[:2] for ln in lines[1:1 + nv]], dtype=float)
    tr = np.array([ln.split()[:4] for ln in lines[1 + nv:1 + nv + nt]], dtype=np.int64)
    return xy, tr[:, :3] - 1, tr[:, 3]


def _read_summary(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        key, sep, value = line.partition("=")
        if sep:
            try:
                out[key.strip()] = float(value) if re.search(r"[.eE]", value) else int(value)
            except ValueError:
                out[key.strip()] = value.strip()
    return out


def _check_positive(name: str, value: float, unit: str) -> None:
    if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
        raise ConfigError(name, value, f"a finite number > 0 {unit}")


def _check_polarisation(polarisation: str) -> None:
    if polarisation not in POLARISATIONS:
        raise ConfigError("polarisation", polarisation, '"P" or "S"')


# A probe's time loop writes its state once a minute of CPU: one costs 1.2 CPU-s at the
# 550k dofs of the paper's 1.5 MHz probes (bench_probe_checkpoint.py), 2 % of the loop, and
# a probe stopped by a kill loses a minute of it at most (run_wave goes on from the last).
CHECKPOINT_SECONDS = 60.0
CHECKPOINT_SLOTS = ("checkpoint_0.txt", "checkpoint_1.txt")
CHECKPOINT_KEY = "checkpoint.key"


def prepare_wave(work_dir: str | Path, mesh_file: str | Path, *, materials: WaveMaterials,
                 frequency_MHz: float, direction: str = "y", dt_us: float | None = None,
                 nsteps: int | None = None, duration_us: float | None = None,
                 n_receivers: int = 100, amplitude_MPa: float = 1.0,
                 mesh_format: str | None = None, damage_file: str | Path | None = None,
                 remesh_h: float = 0.0, energy_every: int = 0, snapshot_steps: tuple = (),
                 solver: str = "MUMPS", state: str = "custom",
                 thickness_hint: float | None = None,
                 bond_size_factor: float = 1.0, checkpoint_every: int = 0,
                 checkpoint_seconds: float = CHECKPOINT_SECONDS,
                 walls: tuple[float, float, float, float] | None = None,
                 wall_tol_mm: float = WALL_CONTACT_TOL_MM,
                 polarisation: str = "P") -> tuple[Path, str]:
    """Validate the inputs, copy them into ``work_dir`` and render ``wave.edp`` there.

    Parameters are those of :func:`run_wave` (without the run controls).

    Returns
    -------
    (Path, str)
        The rendered program and its sha256.
    """
    if direction not in DIRECTION_LABELS:
        raise ConfigError("direction", direction, '"x" or "y"')
    _check_polarisation(polarisation)
    _check_positive("frequency_MHz", frequency_MHz, "MHz")
    _check_positive("amplitude_MPa", amplitude_MPa, "MPa")
    if not isinstance(n_receivers, int) or n_receivers < 2:
        raise ConfigError("n_receivers", n_receivers, "an integer >= 2")
    if solver not in ("MUMPS", "default"):
        raise ConfigError("solver", solver, '"MUMPS" or "default"')
    if remesh_h < 0:
        raise ConfigError("remesh_h", remesh_h, ">= 0 mm (0: no re-meshing)")
    if not 0.05 <= bond_size_factor <= 1:
        raise ConfigError("bond_size_factor", bond_size_factor, "0.05 to 1 (1: uniform)")
    dt = float(dt_us) if dt_us else auto_dt(frequency_MHz)
    _check_positive("dt_us", dt, "µs")
    if dt > 1 / (8 * frequency_MHz):
        raise ConfigError("dt_us", dt, f"<= 1/(8 f) = {1 / (8 * frequency_MHz):.4g} µs")
    if nsteps is None:
        if not duration_us:
            if thickness_hint is None:
                raise ConfigError("duration_us", duration_us,
                                  "> 0 µs, or give thickness_hint for the automatic length")
            duration_us = auto_duration(thickness_hint, materials.slowest(polarisation),
                                        frequency_MHz)
        _check_positive("duration_us", duration_us, "µs")
        nsteps = math.ceil(duration_us / dt - 1e-9)
    if nsteps < 1:
        raise ConfigError("nsteps", nsteps, ">= 1")
    if not isinstance(checkpoint_every, int) or checkpoint_every < 0:
        raise ConfigError("checkpoint_every", checkpoint_every, "an integer >= 0 (0: by time)")
    if not checkpoint_seconds >= 0:
        raise ConfigError("checkpoint_seconds", checkpoint_seconds, ">= 0 s (0: none)")
    if not (isinstance(wall_tol_mm, (int, float)) and 0 <= wall_tol_mm <= 0.01):
        raise ConfigError("wall_tol_mm", wall_tol_mm, "0 to 0.01 mm")
    if walls is not None:
        walls = tuple(float(w) for w in walls)
        if (len(walls) != 4 or not all(math.isfinite(w) for w in walls)
                or not (walls[0] < walls[1] and walls[2] < walls[3])):
            raise ConfigError("walls", walls, "(left, right, bottom, top) in mm, "
                              "left < right and bottom < top")
    mesh_file = Path(require_file(mesh_file, "cemgran mesh / cemgran load"))
    if mesh_format is None:
        mesh_format = mesh_file_format(mesh_file)
    if mesh_format not in ("gmsh", "freefem"):
        raise ConfigError("mesh_format", mesh_format, '"gmsh" or "freefem"')
    snapshot_steps = tuple(sorted({int(s) for s in snapshot_steps if 0 < int(s) <= nsteps}))
    if len(snapshot_steps) > MAX_SNAPSHOTS:
        raise ConfigError("snapshot_steps", len(snapshot_steps), f"<= {MAX_SNAPSHOTS} snapshots")

    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    # The program reads its inputs from its own directory (rerunnable by hand).
    local_mesh = work / "state_mesh.msh"
    if mesh_file.resolve() != local_mesh.resolve():
        shutil.copyfile(mesh_file, local_mesh)
    local_damage = None
    if damage_file is not None:
        local_damage = work / "state_damage.txt"
        src = Path(require_file(damage_file, "cemgran load"))
        if src.resolve() != local_damage.resolve():
            shutil.copyfile(src, local_damage)
    nbvx = 0
    if remesh_h > 0:
        # Vertices of a uniform mesh of size h: area / (h² √3/2), the area bounded by the
        # bounding box; a generous margin, since adaptmesh truncates silently at nbvx.
        x0, x1, y0, y1 = _mesh_bbox(local_mesh)
        nbvx = int(4 * (x1 - x0) * (y1 - y0) / (remesh_h ** 2 * math.sqrt(3) / 2)) + 20000
        if bond_size_factor < 1:
            nbvx *= 3       # the refined bonds: a few per cent of the area at (1/0.3)² density

    src_lab, rec_lab, lat = DIRECTION_LABELS[direction]
    m = materials
    context = {
        "state": state, "frequency_MHz": float(frequency_MHz),
        "amplitude_MPa": float(amplitude_MPa), "dt_us": dt, "nsteps": int(nsteps),
        "n_receivers": int(n_receivers), "direction": direction, "label_source": src_lab,
        "label_receiver": rec_lab, "label_lateral": list(lat), "bond_tag0": BOND_TAG0,
        "progress_every": max(1, nsteps // 100), "energy_every": int(energy_every),
        "snapshot_steps": list(snapshot_steps),
        "rho_grain": float(m.rho_grain), "lambda_grain": float(m.lambda_grain),
        "mu_grain": float(m.mu_grain), "rho_bond": float(m.rho_bond),
        "lambda_bond": float(m.lambda_bond), "mu_bond": float(m.mu_bond),
        "mesh_format": mesh_format, "mesh_file": local_mesh.name,
        "damage_file": local_damage.name if local_damage else "",
        "remesh_h": float(remesh_h), "nbvx": nbvx, "solver": solver,
        "bond_size_factor": float(bond_size_factor),
        "checkpoint_every": int(checkpoint_every),
        "checkpoint_seconds": float(checkpoint_seconds),
        "walls_given": 0 if walls is None else 1,
        "walls": [0.0, 0.0, 0.0, 0.0] if walls is None else list(walls),
        "wall_tol_mm": float(wall_tol_mm), "polarisation": polarisation,
    }
    return render("wave.edp.j2", work / "wave.edp", **context)


def checkpoint_key(program_sha256: str, work: Path) -> str:
    """What a checkpoint of ``work`` is valid for: the program and its copied inputs."""
    h = hashlib.sha256(program_sha256.encode())
    for name in ("state_mesh.msh", "state_damage.txt"):
        f = work / name
        h.update(f.read_bytes() if f.is_file() else b"none")
    return h.hexdigest()


def _checkpoint_step(path: Path) -> int | None:
    """The step a complete checkpoint file holds, or None (missing, or cut short)."""
    try:
        with open(path, "rb") as fh:
            first = fh.readline().split()
            fh.seek(max(0, path.stat().st_size - 64))
            last = fh.read().split()
    except OSError:
        return None
    if len(first) != 1 or len(last) < 2 or last[-2] != b"end" or last[-1] != first[0]:
        return None
    return int(first[0])


def resumable_checkpoint(work: str | Path, key: str) -> tuple[Path, int] | None:
    """The checkpoint of an interrupted probe in ``work`` to go on from, if any.

    The later of the two slots that is complete, when ``work`` holds the key of this
    program and inputs (:func:`checkpoint_key`) and a trace record at least that long.
    """
    work = Path(work)
    kfile = work / CHECKPOINT_KEY
    if not kfile.is_file() or kfile.read_text().strip() != key:
        return None
    found = [(step, work / name) for name in CHECKPOINT_SLOTS
             if (step := _checkpoint_step(work / name)) is not None]
    traces = work / "traces.txt"
    if not found or not traces.is_file():
        return None
    step, path = max(found)
    with open(traces, "rb") as fh:
        complete = sum(1 for line in fh if line.endswith(b"\n"))
    return (path, step) if complete >= step + 1 else None


def _cut_records(work: Path, step: int, dt: float, snapshot_steps: tuple) -> None:
    """Cut a probe's records back to what they were at its checkpoint ``step``."""
    traces = work / "traces.txt"
    with open(traces, "rb") as fh:
        lines = [next(fh) for _ in range(step + 1)]      # t = 0, dt, ..., step dt
    traces.write_bytes(b"".join(lines))
    energy = work / "energy.txt"
    if energy.is_file():
        kept = [ln for ln in energy.read_bytes().splitlines(keepends=True)
                if ln.endswith(b"\n") and float(ln.split()[0]) <= (step + 0.5) * dt]
        energy.write_bytes(b"".join(kept))
    written = sum(1 for s in sorted({int(s) for s in snapshot_steps}) if 0 < s <= step)
    for snap in work.glob("snap_*.txt"):
        if int(snap.stem.split("_")[1]) >= written:
            snap.unlink()


def run_wave(work_dir: str | Path, mesh_file: str | Path, *, materials: WaveMaterials,
             frequency_MHz: float, direction: str = "y", dt_us: float | None = None,
             nsteps: int | None = None, duration_us: float | None = None,
             n_receivers: int = 100, amplitude_MPa: float = 1.0,
             mesh_format: str | None = None, damage_file: str | Path | None = None,
             remesh_h: float = 0.0, energy_every: int = 0, snapshot_steps: tuple = (),
             solver: str = "MUMPS", timeout: float | None = None,
             progress: Progress | None = None, state: str = "custom",
             thickness_hint: float | None = None,
             bond_size_factor: float = 1.0, checkpoint_every: int = 0,
             checkpoint_seconds: float = CHECKPOINT_SECONDS,
             walls: tuple[float, float, float, float] | None = None,
             wall_tol_mm: float = WALL_CONTACT_TOL_MM,
             polarisation: str = "P") -> WaveResult:
    """Render and run ``wave.edp.j2`` on one mesh; read its outputs back.

    A probe interrupted in its time loop (a kill, the end of a session) goes on from its
    last checkpoint when it is run again with the same program and inputs; its traces are
    those of an uninterrupted run.

    Parameters
    ----------
    work_dir : path-like
        Directory of the run (created; receives the program, a copy of the inputs and the
        raw outputs).
    mesh_file : path-like
        The state's mesh: gmsh MSH 2.2 (cemgran.meshing or a loading state) or a FreeFEM
        ``savemesh`` file (a loading state of an older run).
    materials : WaveMaterials
        Undamaged phase properties.
    frequency_MHz : float
        Pulse frequency f, MHz.
    direction : {"y", "x"}
        Probing axis: ``y`` top → bottom, ``x`` left → right.
    dt_us : float, optional
        Time step (default 1/(40 f)).
    nsteps, duration_us : optional
        Number of steps, or record length (default: 3 transits at the slowest speed of
        ``materials`` across ``thickness_hint`` plus the pulse).
    n_receivers : int
        Receivers on the receiving wall.
    amplitude_MPa : float
        Pulse amplitude A.
    mesh_format : {"gmsh", "freefem"}, optional
        Guessed from the file's first line when omitted.
    damage_file : path-like, optional
        P1dc ``d[]`` on ``mesh_file`` (FreeFEM ``ofstream << d[]``); none means d = 0.
    remesh_h : float
        Re-mesh uniformly at this size with ``adaptmesh`` (0: use the mesh as is).
    energy_every : int
        Compute the discrete energy every this many steps (0: never).
    snapshot_steps : tuple of int
        Steps at which the P0 normal-stress field is written (Figure 9).
    solver : {"MUMPS", "default"}
        Sparse direct solver (MUMPS_seq, or FreeFEM's default sparsesolver).
    timeout : float, optional
        Seconds before the program is killed.
    progress : callable, optional
        Receives the parsed ``PROGRESS`` fields.
    state : str
        Name of the state (written in the program's header).
    thickness_hint : float, optional
        Sample extent along the probing axis used by the automatic duration, mm.
    bond_size_factor : float
        With ``remesh_h``: element size in the bonds relative to ``remesh_h`` (1: the
        paper's uniform mesh; < 1 refines the thin bonds, graded back to ``remesh_h``).
    checkpoint_every : int
        Steps between checkpoints of the time loop (0: by time, ``checkpoint_seconds``).
    checkpoint_seconds : float
        With ``checkpoint_every`` 0: CPU seconds of the loop between checkpoints (0: none).
        Checkpoints do not change the result.
    walls : (left, right, bottom, top), optional
        The wall planes of the state, mm (:meth:`WallPlanes.as_tuple`). Default: each
        wall where its labelled flats lie, when they lie on one line to ``wall_tol_mm``,
        else at the mesh's extent on that side.
    wall_tol_mm : float
        A free surface this near a wall's plane touches it (:data:`WALL_CONTACT_TOL_MM`).
    polarisation : {"P", "S"}
        ``P``: normal pulse, σ_nn recorded, frictionless walls (the paper's). ``S``:
        tangential pulse, σ_xy recorded, the receiving wall holding both components and
        the lateral walls the one along the probing axis (module docstring).

    Returns
    -------
    WaveResult
    """
    program, sha = prepare_wave(
        work_dir, mesh_file, materials=materials, frequency_MHz=frequency_MHz,
        direction=direction, dt_us=dt_us, nsteps=nsteps, duration_us=duration_us,
        n_receivers=n_receivers, amplitude_MPa=amplitude_MPa, mesh_format=mesh_format,
        damage_file=damage_file, remesh_h=remesh_h, energy_every=energy_every,
        snapshot_steps=snapshot_steps, solver=solver, state=state,
        thickness_hint=thickness_hint, bond_size_factor=bond_size_factor,
        checkpoint_every=checkpoint_every, checkpoint_seconds=checkpoint_seconds,
        walls=walls, wall_tol_mm=wall_tol_mm, polarisation=polarisation)
    work = program.parent
    key = checkpoint_key(sha, work)
    resume = resumable_checkpoint(work, key)
    summary = work / "summary.txt"
    summary.unlink(missing_ok=True)
    args: list[str] = []
    if resume is None:
        for old in [*work.glob("snap_*.txt"), *(work / n for n in (
                "traces.txt", "energy.txt", "receivers.txt", "wave_mesh.msh",
                "state_contacts.msh",
                *CHECKPOINT_SLOTS))]:
            old.unlink(missing_ok=True)
        (work / CHECKPOINT_KEY).write_text(key + "\n")
    else:
        path, step = resume
        _cut_records(work, step, float(dt_us) if dt_us else auto_dt(frequency_MHz),
                     tuple(snapshot_steps))
        args = ["-restart-from", path.name]
        print(f"{work.name}: going on from the checkpoint of step {step}",
              file=sys.stderr, flush=True)
    run(program, args=args, timeout=timeout, progress=progress, log=work / "freefem.log")
    res = read_wave_outputs(work, program_sha256=sha)
    for done in (*CHECKPOINT_SLOTS, CHECKPOINT_KEY):
        (work / done).unlink(missing_ok=True)
    for notice in (state_mesh_notice(res.summary),
                   wave_mesh_notice(res.summary, remesh_h, bond_size_factor)):
        if notice:
            print(f"WARNING {work.name}: {notice}", file=sys.stderr, flush=True)
    return res


WAVE_MESH_KINDS = {0: "the state's own mesh", 1: "a uniform re-mesh", 2: "a graded re-mesh"}
WAVE_MESH_LABELS = {0: "state", 1: "uniform", 2: "graded"}     # their names in reports
# what a report's label stands for
WAVE_MESH_PHRASES = {WAVE_MESH_LABELS[k]: v for k, v in WAVE_MESH_KINDS.items()}


def wave_mesh_label(attrs: dict) -> str | None:
    """The wave mesh a probe ran on: ``graded`` or ``uniform`` re-mesh, or the ``state``'s
    own mesh (bamg refused the re-mesh); None when the probe does not say."""
    kind = attrs.get("fem_wave_mesh_kind")
    return None if kind is None else WAVE_MESH_LABELS.get(int(kind), str(kind))


def wave_mesh_notice(summary: dict, remesh_h: float, bond_size_factor: float) -> str | None:
    """What to tell the user when the wave mesh is not the one asked for, else None.

    The wave program falls back from the graded re-mesh to a uniform one, then to the
    state's own mesh, when bamg refuses a state (boundaries that touch or cross, a cement
    free surface folded onto a bead); ``summary["wave_mesh_kind"]`` says which it made.
    """
    if remesh_h <= 0 or "wave_mesh_kind" not in summary:
        return None
    wanted = 2 if bond_size_factor < 1 else 1
    got = int(summary["wave_mesh_kind"])
    if got >= wanted:
        return None
    return (f"the state could not be re-meshed at h = {remesh_h:g} mm (bamg refused it: "
            f"crossing boundaries?); it was probed on {WAVE_MESH_KINDS[got]}")


def state_mesh_notice(summary: dict) -> str | None:
    """What to tell the user when the state mesh was used without its boundary rebuilt.

    The wave program rebuilds the state's boundary with FreeFEM's ``trunc``, which FreeFEM
    4.9 refuses on a triangle too thin for its vertex search (a cement triangle crushed flat
    by the loading); the state is then probed as read (``summary["state_truncated"]`` 0).
    """
    if int(summary.get("state_truncated", 1)):
        return None
    r = float(summary.get("state_min_inradius_mm", float("nan")))
    return (f"the state mesh holds a triangle {r * 1e6:.3g} nm across (inradius), too thin "
            "for FreeFEM's trunc: its boundary was taken as read")


def _mesh_bbox(path: Path) -> tuple[float, float, float, float]:
    """x/y bounds of the vertices of a gmsh MSH 2.2 or FreeFEM mesh file."""
    xy = read_freefem_mesh(path)[0]
    x, y = xy[:, 0], xy[:, 1]
    return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def read_wave_outputs(work: str | Path, program_sha256: str = "") -> WaveResult:
    """Read the raw outputs of a finished wave program in ``work``."""
    work = Path(work)
    data = np.loadtxt(work / "traces.txt", ndmin=2)
    rec = np.loadtxt(work / "receivers.txt", ndmin=2)
    summary = _read_summary(work / "summary.txt")
    energy = None
    en = work / "energy.txt"
    if en.is_file() and en.stat().st_size > 0:
        energy = np.loadtxt(en, ndmin=2)
    snaps = []
    for k in range(MAX_SNAPSHOTS):
        p = work / f"snap_{k}.txt"
        if not p.is_file():
            break
        vals = np.array(p.read_text().split(), dtype=float)
        snaps.append((float(vals[0]), vals[2:]))
    region = np.rint(rec[:, 3]).astype(np.int64)
    inside = rec[:, 4] > 0.5
    region = np.where(inside, region, 0)
    offset = rec[:, 5] if rec.shape[1] > 5 else np.zeros(len(rec))
    return WaveResult(time=data[:, 0], source=data[:, 1],
                      traces=np.ascontiguousarray(data[:, 2:].T),
                      receiver_position=rec[:, 0], receiver_xy=rec[:, 1:3],
                      receiver_region=region, summary=summary, energy=energy,
                      snapshots=snaps, receiver_offset=offset, work_dir=work,
                      program_sha256=program_sha256)


# ----------------------------------------------------------------------------- stage


def state_strain(cfg: RunConfig, state: str, out_dir: str | Path | None = None) -> float:
    """The macroscopic strain of a named state (``initial`` → 0, ``e0.0051`` → 0.0051).

    A state that is not a configured one (where a stopped loading stood,
    :func:`cemgran.loading.adopt_stop_state`) has its exact strain in the first line of
    its ``fields.txt`` in ``out_dir``; without it, the strain its name gives.
    """
    if state == "initial":
        return 0.0
    for s in cfg.loading.states:
        if state_name(s) == state:
            return float(s)
    fields = Path(out_dir) / "loading" / "states" / state / "fields.txt" if out_dir else None
    if fields is not None and fields.is_file():
        from .loading import state_file_strain

        if (exact := state_file_strain(fields)) is not None:
            return exact
    m = re.fullmatch(r"e(\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)", state)
    if not m:
        raise ConfigError("state", state, '"initial" or a stored state name such as "e0.0051"')
    return float(m.group(1))


def stored_states(out_dir: str | Path) -> list[str]:
    """Names of the loading states stored in ``DIR/loading/states`` (with mesh and damage)."""
    root = Path(out_dir) / "loading" / "states"
    if not root.is_dir():
        return []
    names = [p.name for p in root.iterdir()
             if (p / "mesh.msh").is_file() and (p / "damage.txt").is_file()]
    return sorted(names, key=lambda n: (n != "initial", n))


@dataclass(frozen=True)
class StateInput:
    """Where the wave program finds a state: mesh, format, damage, re-meshing size."""

    mesh_file: Path
    mesh_format: str
    damage_file: Path | None
    remesh_h: float


def state_input(cfg: RunConfig, out_dir: str | Path, state: str,
                mesh_source: str = "auto") -> StateInput:
    """Locate the files of ``state`` in the run directory.

    Parameters
    ----------
    mesh_source : {"auto", "wave", "loading", "state"}
        ``state``: every state, the initial one included, on its own loading mesh as the
        loading stage stored it (``DIR/loading/states/<state>/{mesh.msh,damage.txt}``;
        before the loading stage ran, the initial state is ``DIR/mesh/loading.msh``),
        with the damage as the loading computed it: no re-mesh, no transfer.
        Otherwise the states are re-meshed at ``mesh.h_wave`` and their damage
        interpolated onto the new mesh; for ``initial``, ``auto``/``wave`` uses
        ``DIR/mesh/wave.msh`` (uniform, d = 0) as is and ``loading`` re-meshes the loading
        stage's own ``states/initial`` (or ``DIR/mesh/loading.msh``) exactly as every
        loading state is. Measured re-meshing bias of V (wave.msh → adaptmesh, 0.15 MHz,
        y, undeformed paper sample): −0.68 % with a uniform adaptmesh at h_wave (the thin
        bonds are smeared), +0.01 % with the bonds refined to 0.3 h_wave. A damaged
        state loses on the re-mesh part of its velocity drop, since the damage localises
        in bands finer than the wave mesh (docs/physics.md, the wave probing).
    """
    out = Path(out_dir)
    if mesh_source not in MESH_SOURCES:
        raise ConfigError("mesh_source", mesh_source, " or ".join(map(repr, MESH_SOURCES)))
    h = 0.0 if mesh_source == "state" else cfg.mesh.h_wave
    if state == "initial":
        if mesh_source in ("loading", "state"):
            sdir = out / "loading" / "states" / "initial"
            if (sdir / "mesh.msh").is_file() and (sdir / "damage.txt").is_file():
                return StateInput(sdir / "mesh.msh", mesh_file_format(sdir / "mesh.msh"),
                                  sdir / "damage.txt", h)
            return StateInput(require_file(out / "mesh" / "loading.msh", "cemgran mesh"),
                              "gmsh", None, h)
        return StateInput(require_file(out / "mesh" / "wave.msh", "cemgran mesh"), "gmsh",
                          None, 0.0)
    sdir = out / "loading" / "states" / state
    mesh_file = require_file(sdir / "mesh.msh", "cemgran load")
    return StateInput(mesh_file, mesh_file_format(mesh_file),
                      require_file(sdir / "damage.txt", "cemgran load"), h)


def state_walls(cfg: RunConfig, out_dir: str | Path | None, state: str) -> WallPlanes:
    """The wall planes of a state: :meth:`WallPlanes.of_state` at the strain the loading
    wrote in the state's ``fields.txt`` (17 digits: where it moved the wall), or, without
    that file, at :func:`state_strain`."""
    strain = None
    if state != "initial" and out_dir is not None:
        fields = Path(out_dir) / "loading" / "states" / state / "fields.txt"
        if fields.is_file():
            from .loading import state_file_strain

            strain = state_file_strain(fields)
    if strain is None:
        strain = state_strain(cfg, state, out_dir)
    return WallPlanes.of_state(cfg, strain)


def check_signal(res: WaveResult, *, state: str, frequency_MHz: float, direction: str,
                 fraction: float = NO_SIGNAL_ENERGY_FRACTION) -> float:
    """Refuse a probe whose receivers recorded no signal.

    The signal is the mean trace m(t) of the receivers on material; its energy ∫ m² dt
    relative to the source's ∫ σ² dt must reach ``fraction``.

    Returns
    -------
    float
        That energy ratio.

    Raises
    ------
    NoSignalError
        Naming the state, frequency and direction, and the likely reason: no material
        touches the receiving (or emitting) wall, the record ends before the wave can
        arrive, or no elastic path joins the source to the receivers.
    """
    s = res.summary
    what = f"probe of state {state} at {frequency_MHz:g} MHz along {direction}"
    _, rec_lab, _ = DIRECTION_LABELS[direction]
    src_lab = DIRECTION_LABELS[direction][0]
    tol = float(s.get("wall_tol_mm", WALL_CONTACT_TOL_MM))

    def wall(lab: int) -> str:
        name = WALL_NAMES[lab]
        coord = {1: "y", 2: "x", 3: "y", 4: "x"}[lab]
        key = {1: "wall_y0", 2: "wall_x1", 3: "wall_y1", 4: "wall_x0"}[lab]
        gap = s.get(f"material_gap_{name}_mm")
        where = f"the {name} wall ({coord} = {float(s[key]):.9g} mm)" if key in s else name
        near = (f"; the material nearest it is {float(gap):.3g} mm away" if gap is not None
                else "")
        return where + near

    on = np.asarray(res.receiver_region) > 0
    if not on.any():
        raise NoSignalError(
            f"{what}: none of the {len(on)} receivers lies on material touching "
            f"{wall(rec_lab)}, beyond the wall-contact tolerance {tol:g} mm: the sample does "
            "not touch the receiving wall at this state (its wall position or mesh are not "
            "the loading's?)")
    if float(s.get("source_length_mm", 1.0)) <= 0:
        raise NoSignalError(
            f"{what}: no material touches {wall(src_lab)}, so the source acts on nothing")
    t = np.asarray(res.time, dtype=float)
    mean = np.asarray(res.traces, dtype=float)[on].mean(axis=0)
    src_energy = float(np.trapezoid(np.asarray(res.source, float) ** 2, t))
    ratio = float(np.trapezoid(mean ** 2, t)) / src_energy if src_energy > 0 else 0.0
    if not ratio >= fraction:
        thickness = float(s.get("thickness_mm", float("nan")))
        reason = (f"the record ends at {t[-1]:.4g} µs; the sample is {thickness:.4g} mm "
                  "thick: is the record long enough for the wave to arrive? Else no elastic "
                  "path joins the source to the receivers (a body on the receiving wall "
                  "held by nothing else, a band of fully damaged cement)")
        raise NoSignalError(
            f"{what}: the {int(on.sum())} receivers on material record "
            f"{'nothing' if ratio == 0 else f'{ratio:.3g} of the source energy'} (at least "
            f"{fraction:g} is a signal): {reason}")
    return ratio


def check_walls(res: WaveResult, *, state: str, walls: WallPlanes) -> None:
    """Refuse a state whose flats do not lie on the wall planes of its strain.

    The loading holds the flats (labels 1-4) on the planes: a flat off its plane by more
    than the wall-contact tolerance means the planes are not this state's, and the wall
    contacts found against them would be wrong.

    Raises
    ------
    ValueError
        Naming the state, the offset and the planes.
    """
    s = res.summary
    off = float(s.get("wall_flat_offset_mm", 0.0))
    tol = float(s.get("wall_tol_mm", WALL_CONTACT_TOL_MM))
    if off > tol:
        raise ValueError(
            f"state {state}: a wall flat lies {off:.3g} mm from its wall's plane (left "
            f"{walls.left:g}, right {walls.right:.9g}, bottom {walls.bottom:g}, top "
            f"{walls.top:.9g} mm), more than the wall-contact tolerance {tol:g} mm: the "
            "state's mesh was not made at the strain its fields.txt (or name) gives")


def probe_dir(out_dir: str | Path, state: str, frequency_MHz: float, direction: str,
              polarisation: str = "P") -> Path:
    """``DIR/probes/<state>-<f>-<dir>`` for a P probe, ``...-<dir>-S`` for an S probe (f
    printed without trailing zeros, e.g. 0.15, 1.5)."""
    _check_polarisation(polarisation)
    tag = SHEAR_TAG if polarisation == "S" else ""
    return Path(out_dir) / "probes" / f"{state}-{frequency_MHz:g}-{direction}{tag}"


def _thickness_hint(cfg: RunConfig, strain: float, direction: str) -> float:
    size = cfg.cell.height if direction == "y" else cfg.cell.width
    return size * (1 - strain) if direction == cfg.loading.axis else size


def render_program(cfg: RunConfig, run_dir: str | Path, state: str = "initial",
                   frequency_MHz: float | None = None, direction: str | None = None,
                   out: str | Path | None = None, polarisation: str | None = None
                   ) -> tuple[Path, str]:
    """Render the wave program of one probe without running it (``cemgran render``).

    The program and copies of its inputs go to ``out``'s directory (default: the probe's
    directory ``DIR/probes/<state>-<f>-<dir>``), where ``FreeFem++ -nw wave.edp`` runs it.

    Returns
    -------
    (Path, str)
        The program and its sha256.
    """
    f = frequency_MHz if frequency_MHz is not None else cfg.probe.frequencies_MHz[0]
    d = direction or cfg.probe.directions[0]
    pol = polarisation or cfg.probe.polarisations[0]
    work = probe_dir(run_dir, state, f, d, pol) if out is None else Path(out).parent
    program, sha = prepare_wave(work, **_stage_arguments(cfg, run_dir, state, f, d,
                                                         polarisation=pol))
    if out is not None and Path(out).resolve() != program.resolve():
        shutil.copyfile(program, out)
        program = Path(out)
    return program, sha


def _stage_arguments(cfg: RunConfig, run_dir: str | Path, state: str, f: float, d: str,
                     materials: WaveMaterials | None = None, mesh_source: str = "auto",
                     state_files: StateInput | None = None,
                     bond_size_factor: float | None = None, polarisation: str = "P") -> dict:
    """Keyword arguments of :func:`prepare_wave` for one probe of the run.

    ``polarisation`` is among them for an S probe only: a P probe's arguments, and so its
    :func:`probe_key`, are what they were before S probes existed.
    """
    _check_polarisation(polarisation)
    si = state_files or state_input(cfg, run_dir, state, mesh_source)
    mats = materials or WaveMaterials.from_config(cfg)
    dt = cfg.probe.dt_us or auto_dt(f)
    hint = _thickness_hint(cfg, state_strain(cfg, state, run_dir), d)
    duration = cfg.probe.duration_us or auto_duration(hint, mats.slowest(polarisation), f)
    shear = {"polarisation": "S"} if polarisation == "S" else {}
    return {**shear,"mesh_file": si.mesh_file, "materials": mats, "frequency_MHz": float(f),
            "walls": state_walls(cfg, run_dir, state).as_tuple(),
            "direction": d, "dt_us": dt, "nsteps": math.ceil(duration / dt - 1e-9),
            "n_receivers": cfg.probe.n_receivers, "amplitude_MPa": cfg.probe.amplitude_MPa,
            "mesh_format": si.mesh_format, "damage_file": si.damage_file,
            "remesh_h": si.remesh_h, "state": state,
            "bond_size_factor": (getattr(cfg.mesh, "wave_bond_factor", WAVE_BOND_FACTOR)
                                 if bond_size_factor is None else bond_size_factor)}


def probe_key(arguments: dict, **more) -> str:
    """Digest of everything a probe's result depends on.

    Its arguments (those of :func:`run_wave`), the contents of its input files (the state's
    mesh and damage), the wave template and the ``edp/`` libraries it includes (not the
    loading's), and ``more``. A
    ``probe.h5`` stamped with the same key is that probe's result: a resumed run keeps it.
    """
    h = hashlib.sha256()
    plain = {k: v for k, v in arguments.items() if k not in ("mesh_file", "damage_file")}
    h.update(json.dumps([plain, more], sort_keys=True, default=repr).encode())
    for k in ("mesh_file", "damage_file"):
        f = arguments.get(k)
        h.update(Path(f).read_bytes() if f else b"none")
    # the wave program's own text and libraries only: a change to the loading's
    # libraries (mechanics.idp, contact.idp...) leaves every probe of a stored state valid
    template = (TEMPLATE_DIR / "wave.edp.j2").read_text()
    h.update(template.encode())
    for name in sorted(included_libraries(template)):
        h.update((EDP_DIR / name).read_bytes())
    return h.hexdigest()


def probe_stage(cfg: RunConfig, out_dir: str | Path, state: str, frequency_MHz: float,
                direction: str, progress: Progress | None = None, *,
                materials: WaveMaterials | None = None, mesh_source: str | None = None,
                snapshots_us: tuple[float, ...] | None = None, energy_every: int = 0,
                state_files: StateInput | None = None, tag: str = "",
                bond_size_factor: float | None = None, polarisation: str = "P") -> Path:
    """Probe one state at one frequency along one axis; write ``probe.h5``.

    Parameters
    ----------
    cfg : RunConfig
        Run configuration (``probe``, ``mesh.h_wave``, materials).
    out_dir : path-like
        The run directory.
    state : str
        ``initial`` or a stored loading state (``e0.0051``...).
    frequency_MHz : float
        Pulse frequency, MHz.
    direction : {"y", "x"}
        Probing axis.
    progress : callable, optional
        Receives dicts ``{"step", "t", "nt", "state", "frequency", "direction", ...}``.
    materials : WaveMaterials, optional
        Override the phase properties (e.g. a glass block for verification).
    mesh_source : {"state", "loading", "wave", "auto"}, optional
        See :func:`state_input`; default ``cfg.probe.mesh_source``.
    snapshots_us : tuple of float, optional
        Times at which the normal-stress field is saved (Figure 9); default
        ``cfg.probe.snapshots_us`` (times beyond the record are dropped).
    energy_every : int
        Record the discrete energy every this many steps (0: off).
    state_files : StateInput, optional
        Bypass the run-directory lookup (tests, foreign meshes).
    tag : str
        Suffix of the output directory (e.g. ``"-loadingmesh"``).
    bond_size_factor : float, optional
        Element size in the bonds of a re-meshed state relative to ``mesh.h_wave``;
        default ``cfg.mesh.wave_bond_factor`` or 0.3 (1: uniform as in the paper). On the
        small sample a uniform adaptmesh at h_wave = 0.08 mm smears the thin bonds (bond
        area +2.7 %) and lowers V by 1.1 % against a converged mesh; 0.3 brings both
        within 0.1 % for 2.2 times the dofs.
    polarisation : {"P", "S"}
        ``P`` the paper's normal pulse (σ_nn recorded), ``S`` a tangential pulse (σ_xy
        recorded; :func:`run_wave`). An S probe's directory ends in ``-S``.

    A ``probe.h5`` already there with the same :func:`probe_key` is kept (not recomputed).

    Returns
    -------
    Path
        ``DIR/probes/<state>-<f>-<dir><tag>/probe.h5`` with datasets ``traces``
        (n_receivers × nt, MPa: σ_nn, or σ_xy for S), ``time`` (µs), ``receiver_position``
        (mm along the wall),
        ``receiver_bead`` (bead index or −1), ``receiver_region``, ``source`` (MPa),
        optional ``energy`` and ``snapshots/``; attributes ``frequency_MHz``,
        ``direction``, ``polarisation``, ``state``, ``strain``, ``thickness_mm``, sizes,
        timings, provenance.

    Raises
    ------
    NoSignalError
        When the receivers recorded no signal (:func:`check_signal`); no ``probe.h5`` is
        written.
    ValueError
        When the state's flats are off the wall planes of its strain (:func:`check_walls`).
    """
    if direction not in DIRECTION_LABELS:
        raise ConfigError("direction", direction, '"x" or "y"')
    _check_positive("frequency_MHz", frequency_MHz, "MHz")
    strain = state_strain(cfg, state, out_dir)
    f = float(frequency_MHz)
    if mesh_source is None:
        mesh_source = cfg.probe.mesh_source
    if snapshots_us is None:
        snapshots_us = cfg.probe.snapshots_us
    kwargs = _stage_arguments(cfg, out_dir, state, f, direction, materials, mesh_source,
                              state_files, bond_size_factor, polarisation)
    dt = kwargs["dt_us"]
    snap_steps = tuple(s for s in (round(t / dt) for t in snapshots_us)
                       if 0 < s <= kwargs["nsteps"])
    pdir = probe_dir(out_dir, state, f, direction, polarisation)
    pdir = pdir.with_name(pdir.name + tag)
    label = {"state": state, "frequency": f"{f:g}", "direction": direction,
             **_shear_label(polarisation)}
    key = probe_key(kwargs, energy_every=energy_every, snapshot_steps=list(snap_steps))
    done = pdir / "probe.h5"
    if done.is_file():
        import h5py

        with h5py.File(done, "r") as h:
            same = h.attrs.get("probe_key") == key
        if same:        # this very probe finished before (an interrupted run resumed)
            return done

    def _progress(fields: dict) -> None:
        if progress:
            progress({**label, **fields})

    t0 = time.perf_counter()
    res = run_wave(pdir, **kwargs, energy_every=energy_every, snapshot_steps=snap_steps,
                   timeout=cfg.probe.timeout_s, progress=_progress)
    wall = time.perf_counter() - t0
    peak_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0  # MiB (Linux: kB)
    check_walls(res, state=state, walls=WallPlanes(*kwargs["walls"]))
    check_signal(res, state=state, frequency_MHz=f, direction=direction)
    return write_probe(pdir / "probe.h5", res, cfg=cfg, state=state, strain=strain,
                       frequency_MHz=f, direction=direction, polarisation=polarisation,
                       wall_s=wall, peak_rss_MiB=peak_rss,
                       mesh_source=mesh_source, state_mesh=str(kwargs["mesh_file"]),
                       probe_key=key)


def write_probe(path: str | Path, res: WaveResult, *, cfg: RunConfig | None, state: str,
                strain: float, frequency_MHz: float, direction: str, wall_s: float = float("nan"),
                peak_rss_MiB: float = float("nan"), polarisation: str = "P", **extra) -> Path:
    """Write a :class:`WaveResult` as ``probe.h5`` (atomically, with provenance).

    Every dataset with a unit has a ``units`` attribute; ``traces`` has the dimension
    scales ``receiver`` and ``time``, ``source`` and the receiver arrays theirs; the root
    attribute ``stress_sign`` is ``"tension positive"``. When the snapshots were stored and
    the wave mesh is beside the file, they are also written as the ParaView series
    ``snapshots.pvd`` (time in µs, :func:`cemgran.vtu.write_snapshot_series`).
    The root attribute ``polarisation`` is ``"P"`` (``traces`` hold σ_nn) or ``"S"``
    (σ_xy).
    """
    _check_polarisation(polarisation)
    component = "xy" if polarisation == "S" else 2 * direction
    applied = "xy" if polarisation == "S" else "nn"
    s = res.summary
    prov = provenance(cfg, program_hash=res.program_sha256)
    path = Path(path)
    with atomic_h5(path, prov) as h:
        h["time"] = res.time
        set_units(h["time"], "us", long_name="lapse time from the start of the pulse")
        h["receiver"] = np.arange(res.traces.shape[0], dtype=np.int64)
        h["receiver"].attrs["long_name"] = "receiver index"
        h.create_dataset("traces", data=res.traces.astype(np.float64), compression="gzip",
                         shuffle=True)
        set_units(h["traces"], "MPa", quantity=f"sigma_{component} (tension positive)")
        attach_axes(h["traces"], h["receiver"], h["time"])
        h["source"] = res.source
        set_units(h["source"], "MPa", quantity=f"applied sigma_{applied} on the emitting "
                  "wall (tension positive)")
        attach_axes(h["source"], h["time"])
        h["receiver_position"] = res.receiver_position
        set_units(h["receiver_position"], "mm", long_name="position along the receiving wall")
        h["receiver_xy"] = res.receiver_xy
        set_units(h["receiver_xy"], "mm")
        h["receiver_bead"] = res.receiver_bead
        h["receiver_region"] = res.receiver_region
        # Not receiver_xy: netCDF readers refuse a variable with one named dimension of two.
        for key in ("receiver_position", "receiver_bead", "receiver_region"):
            attach_axes(h[key], h["receiver"])
        if res.receiver_offset is not None:
            h["receiver_offset"] = res.receiver_offset
            set_units(h["receiver_offset"], "mm",
                      long_name="distance from the receiving wall's plane, > 0 inside")
            attach_axes(h["receiver_offset"], h["receiver"])
        if res.energy is not None:
            h["energy"] = res.energy
            h["energy"].attrs["columns"] = "t_us, energy_MPa_mm2"
            set_units(h["energy"], "us, MPa mm2")
        if res.snapshots:
            g = h.create_group("snapshots")
            g.attrs["mesh"] = "wave_mesh.msh (MSH 2.2, beside this file)"
            for k, (t, vals) in enumerate(res.snapshots):
                ds = g.create_dataset(f"{k}", data=vals, compression="gzip")
                ds.attrs["t_us"] = t
                set_units(ds, "MPa", quantity=f"P0 sigma_{component} per triangle "
                          "(tension positive)")
        a = h.attrs
        a["frequency_MHz"] = float(frequency_MHz)
        a["direction"] = direction
        a["polarisation"] = polarisation
        a["state"] = state
        a["strain"] = float(strain)
        a["thickness_mm"] = float(s.get("thickness_mm", float("nan")))
        a["dt_us"] = float(s.get("dt_us", res.time[1] - res.time[0]))
        a["n_receivers"] = int(res.traces.shape[0])
        a["stress_sign"] = STRESS_SIGN
        a["sign_convention"] = f"continuum mechanics: tension > 0; source = applied sigma_{applied}"
        a["wall_s"] = float(wall_s)
        a["peak_rss_MiB"] = float(peak_rss_MiB)
        for key, value in s.items():
            a[f"fem_{key}"] = value
        for key, value in extra.items():
            a[key] = value if isinstance(value, (int, float, str)) else json.dumps(value)
    mesh = path.parent / "wave_mesh.msh"
    if res.snapshots and mesh.is_file():
        # Figure 9's fields for ParaView: snapshots.pvd and snapshots/snap_<k>.vtu here.
        from .vtu import write_snapshot_series

        write_snapshot_series(path.parent, res.snapshots, *read_freefem_mesh(mesh),
                              component=snapshot_component(direction, polarisation))
    return path


def read_probe(path: str | Path) -> dict:
    """A ``probe.h5`` as a dict of arrays plus ``attrs``."""
    import h5py

    with h5py.File(path, "r") as h:
        out = {k: h[k][()] for k in h if k != "snapshots"}
        out["attrs"] = {k: (v.item() if isinstance(v, np.generic) else v)
                        for k, v in h.attrs.items()}
        if "snapshots" in h:
            out["snapshots"] = [(float(h["snapshots"][k].attrs["t_us"]), h["snapshots"][k][()])
                                for k in sorted(h["snapshots"].keys(), key=int)]
    return out


# ----------------------------------------------------------------------------- many probes


def probe_tasks(cfg: RunConfig, out_dir: str | Path) -> list[tuple[str, float, str, str]]:
    """(state, frequency, direction, polarisation) of every probe the configuration asks for.

    ``probe.states`` empty means every stored loading state, plus ``initial`` (from
    ``DIR/mesh/wave.msh``) when the loading stage stored none for strain 0. The P probes
    of a state come before its S probes.
    """
    states = list(cfg.probe.states)
    if not states:
        states = stored_states(out_dir)
        if "initial" not in states:
            states.insert(0, "initial")
    return [t for s in states for t in state_probe_tasks(cfg, s)]


def state_probe_tasks(cfg: RunConfig, state: str) -> list[tuple[str, float, str, str]]:
    """(state, frequency, direction, polarisation) of the probes the configuration asks of
    one state: its P probes before its S probes."""
    return [(state, float(f), d, pol) for pol in cfg.probe.polarisations
            for f in cfg.probe.frequencies_MHz for d in cfg.probe.directions]


def _shear_label(polarisation: str = "P") -> dict:
    """The progress label's polarisation: shown for an S probe only, so that the P probes'
    lines read as they did."""
    return {"polarisation": "S"} if polarisation == "S" else {}


def _probe_worker(args) -> str:
    cfg, out_dir, state, f, d, pol = args
    return str(probe_stage(cfg, out_dir, state, f, d, progress=_worker_progress,
                           polarisation=pol))


# ------------------------------------------------------------- like-for-like references

# probes/initial-<f>-<dir>-ref-<kind>: the initial state probed on the kind of wave mesh
# (WAVE_MESH_LABELS) some later state fell back to, the reference of that state's dV/V.
REFERENCE_TAG = "-ref-"


def reference_label(probe_path: str | Path) -> str | None:
    """The wave-mesh kind a reference probe stands for (``probes/initial-0.15-x-ref-uniform/
    probe.h5`` → ``"uniform"``), None for the probe of a state."""
    name = Path(probe_path).parent.name
    return name.split(REFERENCE_TAG, 1)[1] if REFERENCE_TAG in name else None


def reference_tag(kind: int) -> str:
    """The suffix of the directory of the initial state's reference probe on ``kind``."""
    return REFERENCE_TAG + WAVE_MESH_LABELS[kind]


def reference_tasks(probe_files: list[str | Path]) -> list[tuple]:
    """The references a set of finished probes needs: ``(frequency, direction, kind)`` for
    P probes, ``(frequency, direction, kind, "S")`` for S probes.

    A state whose graded wave re-mesh bamg refused is probed on a coarser kind of mesh (a
    uniform re-mesh, or its own loading mesh), which alone shifts V: on the ``paper-x``
    sample the initial state on the uniform re-mesh is 2.0 % slower than on the graded one
    (2563.7 against 2615.3 m/s at 0.15 MHz along x). The dV/V of such a state is like for
    like against the initial state probed on its kind of mesh; this lists those to make.
    Only for an initial state re-meshed from the loading's (``probe.mesh_source =
    "loading"``), whose kinds are those of the states.
    """
    import h5py

    initial: dict[tuple, int] = {}
    others: dict[tuple, set[int]] = {}
    for path in probe_files:
        if reference_label(path) is not None:
            continue
        with h5py.File(path, "r") as h:
            a = h.attrs
            if "fem_wave_mesh_kind" not in a:
                continue
            key = (round(float(a["frequency_MHz"]), 9), str(a["direction"]))
            if str(a.get("polarisation", "P")) == "S":
                key += ("S",)
            kind = int(a["fem_wave_mesh_kind"])
            if str(a["state"]) == "initial":
                if str(a.get("mesh_source", "")) == "loading":
                    initial[key] = kind
            else:
                others.setdefault(key, set()).add(kind)
    return [(*key[:2], k, *key[2:]) for key, kinds in sorted(others.items()) if key in initial
            for k in sorted(kinds) if k < initial[key]]


def reference_probe(cfg: RunConfig, out_dir: str | Path, frequency_MHz: float,
                    direction: str, kind: int, progress: Progress | None = None,
                    polarisation: str = "P") -> Path:
    """Probe the initial state on the kind of wave mesh ``kind`` (1 a uniform re-mesh at
    ``mesh.h_wave``, 0 its own loading mesh as is); see :func:`reference_tasks`.

    Returns
    -------
    Path
        ``DIR/probes/initial-<f>-<dir>-ref-<kind label>/probe.h5`` (S:
        ``initial-<f>-<dir>-S-ref-<kind label>``).

    Raises
    ------
    ConfigError
        For a kind other than 0 or 1.
    RuntimeError
        When the wave program made another kind of mesh than asked.
    """
    if kind not in (0, 1):
        raise ConfigError("kind", kind, "0 (the state's own mesh) or 1 (a uniform re-mesh)")
    si = state_input(cfg, out_dir, "initial", "loading")
    if kind == 0:
        si = replace(si, remesh_h=0.0)
    path = probe_stage(cfg, out_dir, "initial", frequency_MHz, direction, progress,
                       mesh_source="loading", state_files=si, bond_size_factor=1.0,
                       tag=reference_tag(kind), polarisation=polarisation)
    import h5py

    with h5py.File(path, "r") as h:
        made = int(h.attrs.get("fem_wave_mesh_kind", kind))
    if made != kind:
        raise RuntimeError(f"{path}: asked for {WAVE_MESH_KINDS[kind]} of the initial state, "
                           f"the wave program made {WAVE_MESH_KINDS.get(made, made)}")
    return path


def _reference_or_none(args, progress: Progress | None = None) -> str | None:
    """:func:`reference_probe`, or None with a warning where it fails: without its
    reference a state is compared with the initial state on the first kind of mesh, and
    the report says so; the run goes on."""
    from .freefem import FreeFemError

    cfg, out_dir, f, d, kind, *pol = args
    pol = pol[0] if pol else "P"
    shear = {"polarisation": "S"} if pol == "S" else {}
    try:
        return str(reference_probe(cfg, out_dir, f, d, kind, progress=progress, **shear))
    except (FreeFemError, RuntimeError, OSError, ValueError) as exc:
        pdir = probe_dir(out_dir, "initial", f, d, pol)
        (pdir.with_name(pdir.name + reference_tag(kind)) / "probe.h5").unlink(missing_ok=True)
        print(f"cemgran: WARNING: no {'S ' if shear else ''}reference for "
              f"{WAVE_MESH_KINDS[kind]} at {f:g} MHz along {d}: {exc}", file=sys.stderr,
              flush=True)
        return None


def _reference_worker(args) -> str | None:
    return _reference_or_none(args, progress=_worker_progress)


_LAST_DECILE: dict[tuple, int] = {}


def _worker_progress(fields: dict) -> None:
    # Workers cannot call the parent's callback: they print a line per tenth of their run
    # on the terminal they share with the parent.
    if "step" not in fields:
        return
    key = (fields.get("state"), fields.get("frequency"), fields.get("direction"),
           fields.get("polarisation", "P"))
    decile = 10 * int(fields["step"]) // max(1, int(fields.get("nt", 1)))
    if decile > _LAST_DECILE.get(key, -1):
        _LAST_DECILE[key] = decile
        pol = " S" if key[3] == "S" else ""
        print(f"probe {key[0]} {key[1]} MHz {key[2]}{pol}: step {fields['step']}/"
              f"{fields.get('nt')} t={fields.get('t')} µs", flush=True)


def probe_all(cfg: RunConfig, out_dir: str | Path, jobs: int = 1,
              progress: Progress | None = None) -> list[Path]:
    """Run every probe of the configuration, ``jobs`` of them side by side.

    Parameters
    ----------
    cfg : RunConfig
    out_dir : path-like
        Run directory.
    jobs : int
        Worker processes (each runs one single-threaded FreeFEM program at a time).
    progress : callable, optional
        With ``jobs == 1``: every progress dict; with a pool: one dict per finished probe
        (``{"done": k, "of": n, "state", "frequency", "direction"}``).

    Returns
    -------
    list of Path
        The ``probe.h5`` files in task order, then the references of the states probed on
        a coarser kind of wave mesh than the initial state (:func:`reference_tasks`).
    """
    if not isinstance(jobs, int) or jobs < 1:
        raise ConfigError("jobs", jobs, "an integer >= 1")
    tasks = probe_tasks(cfg, out_dir)
    paths = _run_tasks(
        _probe_worker, lambda args: probe_stage(*args[:5], progress=progress,
                                                polarisation=args[5]),
        [((cfg, str(out_dir), s, f, d, pol),
          {"state": s, "frequency": f"{f:g}", "direction": d, **_shear_label(pol)})
         for s, f, d, pol in tasks], jobs, progress)
    refs = reference_tasks(paths)
    return paths + [r for r in _run_tasks(
        _reference_worker, lambda args: _reference_or_none(args, progress=progress),
        [((cfg, str(out_dir), *ref), {"state": "initial" + reference_tag(ref[2]),
                                      "frequency": f"{ref[0]:g}", "direction": ref[1],
                                      **_shear_label(*ref[3:])})
         for ref in refs],
        jobs, progress) if r is not None]


def _run_tasks(worker: Callable, inline: Callable, tasks: list[tuple[tuple, dict]],
               jobs: int, progress: Progress | None) -> list[Path | None]:
    """Run each task ``(args, label)``, ``jobs`` side by side; the paths in task order
    (None where the task gave none).

    One at a time: ``inline(args)`` in this process (every progress dict reaches
    ``progress``); with a pool: ``worker(args)``, one progress dict per finished task
    (``{"done": k, "of": n, **label}``).
    """
    def as_path(result) -> Path | None:
        return None if result is None else Path(result)

    if jobs == 1 or len(tasks) <= 1:
        return [as_path(inline(args)) for args, _ in tasks]
    results: dict[int, Path | None] = {}
    with ProcessPoolExecutor(max_workers=min(jobs, len(tasks))) as pool:
        futs = {pool.submit(worker, args): i for i, (args, _) in enumerate(tasks)}
        for k, fut in enumerate(as_completed(futs), 1):
            i = futs[fut]
            results[i] = as_path(fut.result())
            if progress:
                progress({"done": str(k), "of": str(len(tasks)), **tasks[i][1]})
    return [results[i] for i in range(len(tasks))]

