"""Typed run configuration: dataclasses, TOML in and out, presets, validation.

Units are those of the FreeFEM programs: lengths in mm, times in µs,
stresses and moduli in MPa unless a name says otherwise (``E_GPa``), densities
in kg/m³, frequencies in MHz. Strains are fractions (0.0158, not 1.58 %).

A configuration is a frozen tree of dataclasses. ``load_config`` builds one from
a preset, an optional TOML file and ``--set dotted.key=value`` overrides, then
``validate`` rejects every invalid value before any computation with a message
naming the key, the value and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, get_type_hints


class ConfigError(ValueError):
    """An invalid configuration value: names the key, the value and what is allowed."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"config: {key} = {value!r} is invalid; allowed: {allowed}")


# ----------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class Material:
    """Isotropic linear elastic material (Table 1 of the paper).

    Attributes
    ----------
    rho : float
        Mass density, kg/m³ (= N·µs²/mm⁴ in the mm/µs/MPa system).
    E_GPa : float
        Young's modulus, GPa.
    nu : float
        Poisson's ratio.
    """

    rho: float = 2600.0
    E_GPa: float = 60.0
    nu: float = 0.24

    @property
    def E(self) -> float:
        """Young's modulus in MPa."""
        return self.E_GPa * 1e3

    @property
    def lame_lambda(self) -> float:
        """First Lamé coefficient λ, MPa (3D / plane strain)."""
        return self.E * self.nu / ((1 + self.nu) * (1 - 2 * self.nu))

    @property
    def lame_mu(self) -> float:
        """Shear modulus μ, MPa."""
        return self.E / (2 * (1 + self.nu))

    @property
    def M(self) -> float:
        """P-wave (uniaxial strain) modulus λ + 2μ, MPa."""
        return self.lame_lambda + 2 * self.lame_mu

    @property
    def bulk(self) -> float:
        """Bulk modulus K = λ + 2μ/3, MPa."""
        return self.lame_lambda + 2 * self.lame_mu / 3

    @property
    def cp(self) -> float:
        """P-wave speed sqrt(M/ρ), mm/µs (= km/s)."""
        return math.sqrt(self.M / self.rho)

    @property
    def cs(self) -> float:
        """S-wave speed sqrt(μ/ρ), mm/µs (= km/s)."""
        return math.sqrt(self.lame_mu / self.rho)


@dataclass(frozen=True)
class BondMaterial(Material):
    """Cement: elastic constants plus von Mises plasticity and Lemaitre damage.

    Attributes
    ----------
    yield_MPa : float
        Yield limit k (κ0 in the paper), MPa.
    eps_p_activation : float
        Accumulated plastic strain at which damage starts.
    eps_p_max : float
        Accumulated plastic strain at which damage reaches ``d_max``.
    d_max : float
        Maximal damage.
    damage : bool
        Switch the damage law off (pure plasticity) for verification.
    """

    rho: float = 1200.0
    E_GPa: float = 3.5
    nu: float = 0.33
    yield_MPa: float = 135.0
    eps_p_activation: float = 0.02
    eps_p_max: float = 0.20
    d_max: float = 0.8
    damage: bool = True


@dataclass(frozen=True)
class CellConfig:
    """The edometric cell D0 = (0, width) × (0, height), mm."""

    width: float = 30.0
    height: float = 10.0


@dataclass(frozen=True)
class PackingConfig:
    """How the sample is built.

    Attributes
    ----------
    kind : str
        ``"disks"`` (cemented bead packing) or ``"block"`` (the whole cell is bond
        material: one region, for verification against analytic solutions).
    n_beads : int
        Number of disks.
    r_min, r_max : float
        Radius range, mm (radii drawn uniformly, then rescaled to hit the fraction).
    packing_fraction : float
        Σπr² / (width·height) of the initial sample.
    n_bonds : int
        Number of cement bonds (the closest pairs are bonded).
    bond_bead_area_ratio : float
        Σ bond area / Σ bead area; sets the cement coat thickness that sizes every
        bond (:func:`cemgran.packing.cement_shares`).
    seed : int
        Seed of the random generator; same seed, same packing.
    g_min, g_max : float
        Range of the per-pair target gaps, mm: every bead pair (and bead–wall pair) gets
        its own target drawn uniformly in [g_min, g_max] (:class:`cemgran.packing.GapLaw`)
        and the jammed contacts end at their targets, so the bond lengths form a
        continuous distribution down to ``g_min`` (the paper's "tend towards zero",
        §2.2). ``g_min`` 1 µm: below the paper's thinnest visible bonds and still meshed
        with at least ``mesh.bond_elements_across`` elements (lower gaps are meshed too:
        :data:`cemgran.meshing.MESH_FILE_SCALE`). ``g_max`` 0.06 mm: wide
        enough that no 2-µm window holds more than 5 % of the bonds, narrow enough that
        most bonds stay below 0.05 mm (Fig. 2c).
    bond_contact_angle : float
        Angle between a bond's free surface and its bead at the contact line, degrees
        (the cement wedge): each free surface is a circular meniscus arc cutting both
        beads at this angle (a pendular bridge). 30°: a wedge that meshes without
        slivers and leaves room for contact arcs up to 44° on a bead.
    bond_clearance : float
        Least distance between a bond and a third bead, and between two bonds that do
        not share a bead, mm (and the angular room kept between bonds on one bead).
    wall_cut : float
        Depth by which a bead touching a wall is cut by it (flat contact), mm.
    wall_contact_gap : float
        Beads that may touch a wall and come closer than this to it in the first quench
        are put onto it and cut (the sample's flats on the walls), mm. Every other bead
        keeps its own target gap to each wall, drawn uniformly in [g_min, this], so that
        the gaps of the beads nearest a wall are continuous down to ``g_min`` too.
    wall_contact_fraction : float
        Share of the beads that may touch each wall (drawn per bead and wall); the
        others stay at their own target gap from it, so that new bead–wall contacts form
        early in a compression (paper §3.3). 0.9: the paper's reception wall carries 26
        beads (§3.2, Fig. 10), and 0.9 puts 23–29 on each long wall of the paper's cell
        (seeds 1–5); the others near a wall, held at gaps of ``g_min`` to
        ``wall_contact_gap``, come in within the first 0.2 % of strain: the paper's
        slight early rise of V. At 0.5 only 11 beads carried the bottom wall of seed 1;
        its V0 was 10 % below the paper's and rose by 5 % by 0.4 % of strain as the
        others came in, five times the paper's rise (``docs/physics.md``).
    """

    kind: str = "disks"
    n_beads: int = 382
    r_min: float = 0.3
    r_max: float = 0.6
    packing_fraction: float = 0.772
    n_bonds: int = 956
    bond_bead_area_ratio: float = 0.0632
    seed: int = 1
    g_min: float = 0.001
    g_max: float = 0.06
    bond_contact_angle: float = 30.0
    bond_clearance: float = 0.01
    wall_cut: float = 0.01
    wall_contact_gap: float = 0.02
    wall_contact_fraction: float = 0.9


@dataclass(frozen=True)
class MeshConfig:
    """gmsh mesh sizes, mm.

    Attributes
    ----------
    h_fine : float
        Loading mesh size in bonds and bead peripheries.
    h_coarse : float
        Loading mesh size in bead cores.
    grading_distance : float
        Distance from a bond over which the size grows from fine to coarse.
    h_wave : float
        Uniform size of the wave mesh.
    periphery_factor : float
        Loading mesh size on bead free surfaces, in units of ``h_fine``.
    wave_bond_factor : float
        Wave mesh size in bonds, in units of ``h_wave`` (a uniform ``h_wave`` turns
        10-µm bonds into slivers).
    wave_grading : float
        Distance over which the wave mesh grows from the bond size back to ``h_wave``,
        in units of ``h_wave``.
    bond_elements_across : float
        Loading mesh: least number of elements across a bond's local thickness, so across
        its thinnest section (the gap on its axis, down to ``packing.g_min``). 2 P2
        elements (5 nodes, a quadratic displacement twice over) keep the ``paper``
        loading mesh near 1 M P2 dofs: 270k triangles / 1.12 M dofs with 2, 440k /
        1.82 M with 3 (seed 1, ``benchmarks/bench_pack_mesh.py``).
    wave_bond_elements_across : float
        Wave mesh: the same for the wave problem, where a bond only needs its area and
        its stiffness (waves are millimetres long): 1.

    Notes
    -----
    The paper-scale defaults (seed 1, measured by ``benchmarks/bench_pack_mesh.py``):
    loading mesh 270k triangles / 1.12 M P2 dofs (min SICN 0.41), wave mesh 189k
    triangles / 796k P2 dofs (min SICN 0.40), both meshes about 35 s of CPU.
    """

    h_fine: float = 0.03
    h_coarse: float = 0.25
    grading_distance: float = 0.25
    h_wave: float = 0.12
    periphery_factor: float = 3.0
    wave_bond_factor: float = 0.3
    wave_grading: float = 1.0
    bond_elements_across: float = 2.0
    wave_bond_elements_across: float = 1.0


@dataclass(frozen=True)
class LoadingConfig:
    """Quasi-static oedometric compression.

    The step control keeps every setting the same in every step: a step is halved where
    it does not converge or where its move would crush the mesh, re-meshed where halving
    does not help, and stops (keeping what it reached) past ``max_cuts`` halvings. The
    erosion of crushed cement is the one safeguard that changes the sample, counted in
    ``loading.h5`` and in the run's summary. Every scalar field reaches the loading program
    under its own name (:func:`cemgran.loading.template_context`); the solver's settings
    outside the configuration, ``max_cuts`` among them, are
    :class:`cemgran.loading.SolverSettings`.

    Attributes
    ----------
    axis : str
        ``"y"`` (top wall moves down) or ``"x"`` (right wall moves left).
    final_strain : float
        Δl / l0 at the end of loading (fraction). The default 1.58 % is the paper's final
        strain (section 2.1).
    n_steps : int
        Number of load steps from 0 to ``final_strain`` (uniform increments). The paper
        does not give its increment; the default 79 gives Δε = 2e-4, which puts every
        default state within half an increment (1e-4) of the load step that stores it and
        0.51 % and 0.54 % on distinct steps. Each step halves itself where it must.
    states : tuple of float
        Strains (fractions) at which snapshots (mesh, damage, plastic strain, stress) are
        kept for the wave probing, each at its nearest load step. The default list holds
        the strains of the paper's Figure 11 (0.51 %, 0.54 %, 0.84 %), elastic states
        before the first damage (0.05-0.2 %) and further strains to the final one.
    cycles : tuple of float
        Strains (fractions, increasing, in (0, ``final_strain``]) at which the piston
        unloads and reloads (``docs/cycles.md``): the state at the strain is committed as
        on a monotonic loading, then the wall moves back in ``cycle_unload_steps`` equal
        steps and forward in ``cycle_reload_steps`` to the same strain, on the same mesh,
        and the loading goes on. Each cycle strain falls on the load step nearest to it,
        one cycle a step at most. Empty, the default: a monotonic loading, as the paper's.
    cycle_unload_fraction : float
        How far a cycle unloads, as the fraction of the macroscopic stress at its start
        left at its bottom (0 <= value < 1; 0 unloads to zero stress). The depth is set
        from the slope of a trial increment of one load step back, so the bottom's stress
        is near this fraction, not exactly at it (on ``small`` 0.50-0.55 for 0.5; the
        curve holds it). The default 0.5 keeps the bottom in compression, away from the
        grain-wall contacts that open near zero stress, while the branch spans half the
        stress: enough rows for the slope.
    cycle_unload_strain : float
        A cap on the depth of a cycle, as a strain amount (fraction, >= 0, below the
        smallest cycle strain); the cycle stops at whichever of this and
        ``cycle_unload_fraction`` it meets first. 0, the default: no cap.
    cycle_unload_steps : int
        Equal steps down to the bottom of a cycle (2 to 100). The default 6: the unloading
        modulus is fitted to the lower half of the branch (``cemgran.cycles``), three rows.
    cycle_reload_steps : int
        Equal steps back up to the cycle strain (1 to 100); the default 6 is the
        unloading's.
    cycle_bottom_states : bool
        Also store the state at the bottom of every cycle, named ``<state>-bottom`` (e.g.
        ``e0.0080-bottom``) at the strain it reached, so that it is probed like the
        others. False, the default: each one is a probe more per frequency and direction.
    von_mises : str
        ``"sqrt3/2"`` (standard σ_eq = √(3/2)|σᴰ|, the default) or ``"sqrt2/3"`` (as
        printed in the paper's Appendix).
    viscosity_MPa : float
        Viscous regularisation η of the bonds' plastic flow, MPa: the stress may exceed
        the yield radius by (1−d)·η·dγ/dε_macro (pseudo-time = macroscopic strain).
        0 is the paper's rate-independent law; the default 0.1 MPa raises the peak
        stress of the ``small`` preset by 7 % and lets Newton converge past it (a bead
        hanging on fully plastic bonds is otherwise a mechanism).
    adapt_every : int
        Re-mesh with ``adaptmesh`` on |Dᵖ| every this many load steps. 0, the default:
        only where a move would distort the mesh even with the ALE motion and two
        halvings, so a run's mesh changes only where it must. The ``paper`` presets set
        20 (``PAPER_ADAPT_EVERY``), the paper's refinement following the plastic zones.
    adapt_ratio : float
        Fine / coarse size ratio of the adapted mesh (fraction); the default 1/4 is the
        paper's (section 2.4).
    erosion_max_fraction : float
        Cap on the area of crushed cement the loading may remove, as a fraction of the
        initial bond area (``edp/erosion.idp``): where a move still inverts bond
        triangles after the ALE motion, a re-mesh and ``max_cuts`` halvings, those are
        removed instead of stopping the run. A safeguard, meant never to act on a sample
        whose bonds are meshed to follow their flow (the eroded area and triangles are
        counted in ``loading.h5``, ``curve/eroded_area`` and ``program_eroded``, and in
        the summary). The default 1e-3 bounds what it may change to a thousandth of the
        cement; 0 turns it off (the run then stops there, naming the bond).
    max_iterations : int
        Newton iterations of an increment before it is halved (10 more, twice at most,
        for one still converging below a residual of 1e-3; 4 times this once the elastic
        fallback starts). The default 25 is over three times what the increments of a
        ``small`` loading take (median 7, 90 % at most 11: its ``curve/iterations``), so
        an increment is halved only when it does not converge.
    tolerance : float
        Relative residual (free dofs' out-of-balance force over the internal force, a
        fraction) below which an increment has converged. The default 1e-6 lies far below
        the discretisation errors the verifications bound: with it the ``block`` loading
        follows the analytic oedometer to 1e-3 and a re-mesh's balancing solve reaches it
        (``docs/verification.md``).
    checkpoint_every : int
        Load steps between checkpoints (resume points of ``cemgran load --resume``). With
        the default 5 an interruption loses at most five steps (about a minute of CPU on
        ``paper``, whose median step takes 12.4 CPU-s: ``docs/performance.md``).
    timeout_s : float
        Wall-clock limit of the FreeFEM program, s. The default 4 h covers the ``paper``
        loading (1 h 08 min wall beside another paper-scale run, ``docs/performance.md``)
        with margin; ``paper-x`` sets 12 h.
    silence_timeout_s : float
        Longest time the loading program may print nothing, s: past it the program is
        taken for hung, killed, and the stage fails saying so (an ensemble's member is
        then tried again from its checkpoint). The program prints a line at every load
        step, at every cut step and after every re-mesh; 1800 s is three times the longest
        silence measured in a ``paper`` loading beside other jobs (602 s, a re-mesh and its
        balance: docs/performance.md; every run records its own as the ``loading.h5``
        attribute ``freefem_longest_silence_s``), and catches a hang hours before
        ``timeout_s`` would.
    memory_share : float
        Largest share of this machine's physical memory the loading program may hold
        resident (a fraction). Past it the program is stopped, and the run goes on with the
        states reached, as after any other stop; ``cemgran run --resume`` continues the
        loading from its last checkpoint. Without this limit the kernel's out-of-memory
        killer would end the program, or a process beside it, and the stage would fail.
        The default 0.5 (11.8 GiB on a 24-GiB machine) is 1.5 times what a ``paper``
        loading holds after its re-meshes (7.6 GiB, seed 1 at 1.52 %); beyond that the
        memory grows only while the step of a crushed bond is halved, without end
        (``docs/results.md``). It leaves the rest to the probes run beside the loading.
        A loading mesh estimated above the limit is refused before anything runs: from the
        configuration (:func:`estimated_sizes`), then from the mesh itself at the start of
        the loading (:func:`cemgran.loading.check_loading_memory`).
    """

    axis: str = "y"
    final_strain: float = 0.0158
    n_steps: int = 79
    states: tuple[float, ...] = (0.0, 0.0005, 0.001, 0.0015, 0.002, 0.004, 0.0051, 0.0054,
                                 0.0065, 0.0084, 0.01, 0.012, 0.014, 0.0158)
    cycles: tuple[float, ...] = ()
    cycle_unload_fraction: float = 0.5
    cycle_unload_strain: float = 0.0
    cycle_unload_steps: int = 6
    cycle_reload_steps: int = 6
    cycle_bottom_states: bool = False
    von_mises: str = "sqrt3/2"
    viscosity_MPa: float = 0.1
    adapt_every: int = 0
    adapt_ratio: float = 0.25
    erosion_max_fraction: float = 1e-3
    max_iterations: int = 25
    tolerance: float = 1e-6
    checkpoint_every: int = 5
    timeout_s: float = 4 * 3600.0
    silence_timeout_s: float = 1800.0
    memory_share: float = 0.5


# Where a probe's wave mesh comes from (ProbeConfig.mesh_source); "auto" is "wave".
MESH_SOURCES = ("state", "loading", "wave", "auto")


@dataclass(frozen=True)
class ProbeConfig:
    """Elastic wave probing of stored states.

    Attributes
    ----------
    frequencies_MHz : tuple of float
        Centre frequencies of the single-sine pulses.
    directions : tuple of str
        ``"y"`` (top → bottom) and/or ``"x"`` (left → right).
    polarisations : tuple of str
        ``"P"`` (the paper's normal pulse, σ_nn recorded) and/or ``"S"`` (a tangential
        pulse, σ_xy recorded: Vs and Vp/Vs, ``docs/shear-waves.md``), each probed at every
        state, frequency and direction. Default ``("P",)``: the paper's probes only, so a
        preset probes what it did before and costs what it did; an S probe's record
        covers 3 transits at the slowest S speed, 1.7 to 1.9 times the time steps of a P
        probe's (the cement's S speed is half its P speed).
    states : tuple of str
        Names of states to probe; empty means every stored state.
    n_receivers : int
        Receivers on the reception wall.
    amplitude_MPa : float
        Amplitude of the overstress pulse (linear problem: only a scale).
    dt_us : float
        Time step, µs; 0 chooses 1/(40 f).
    duration_us : float
        Record length, µs; 0 chooses 3 transit times at the bond speed plus the pulse.
    snapshots_us : tuple of float
        Times at which the normal-stress field is saved (Figure 9), µs.
    mesh_source : str
        The mesh the waves run on. ``"state"`` (the default): every state, the initial
        one included, on its own loading mesh with the damage as the loading computed it.
        ``"loading"``: every state re-meshed at ``mesh.h_wave`` (graded by
        ``mesh.wave_bond_factor`` in the bonds), its damage interpolated, the initial
        state re-meshed the same way; ``"wave"``: the same, with the gmsh
        ``mesh/wave.msh`` as is for the initial state. The default because the damage
        localises in bands finer than a wave re-mesh: on the ``paper`` sample (seed 4)
        at 1.0 % the graded re-mesh gave dV/V = −5.72 % where the state's own mesh gives
        −7.99 %, for the same ∫d within 0.6 % (docs/physics.md, the wave probing). It
        has more dofs (1.1–1.2 M against 0.67–0.69 M): a probe takes 118 s against 111 s
        at 0.15 MHz, 537 s against 294 s at 1.5 MHz.
    timeout_s : float
        Wall-clock limit of one probe, s.
    """

    frequencies_MHz: tuple[float, ...] = (0.15, 1.5)
    directions: tuple[str, ...] = ("y",)
    polarisations: tuple[str, ...] = ("P",)
    states: tuple[str, ...] = ()
    n_receivers: int = 1000
    amplitude_MPa: float = 1.0
    dt_us: float = 0.0
    duration_us: float = 0.0
    snapshots_us: tuple[float, ...] = (2.0, 2.64)
    mesh_source: str = "state"
    timeout_s: float = 3600.0


@dataclass(frozen=True)
class DvvConfig:
    """dv/v measurement parameters (namespaced as in MSNoise).

    Attributes
    ----------
    mwcs_window_us, mwcs_step_us : float
        Moving-window length and step, µs.
    mwcs_fmin_MHz, mwcs_fmax_MHz : float
        Frequency band of the phase fit, MHz.
    mwcs_smoothing : int
        Half-width (bins) of the Hann smoothing of the spectra.
    mwcs_min_coherence : float
        Windows below this mean coherence are left out of the δt(t) regression.
    tmin_us, tmax_us : float
        Lapse-time range used for dv/v, µs (tmax 0 means the end of the record).
    stretching_max : float
        Largest |ε| searched by stretching.
    stretching_n : int
        Number of trial stretches of the grid search.
    tof_threshold : float
        The first peak is the first extremum above this fraction of the trace's maximum.
    tof_half_window : float
        Half-width of the least-squares parabola refining a peak, in pulse periods.
    """

    mwcs_window_us: float = 4.0
    mwcs_step_us: float = 1.0
    mwcs_fmin_MHz: float = 0.75
    mwcs_fmax_MHz: float = 2.25
    mwcs_smoothing: int = 5
    mwcs_min_coherence: float = 0.5
    tmin_us: float = 0.0
    tmax_us: float = 0.0
    stretching_max: float = 0.05
    stretching_n: int = 1001
    tof_threshold: float = 0.5
    tof_half_window: float = 0.125


@dataclass(frozen=True)
class RunConfig:
    """The whole run: every stage's section."""

    name: str = "paper"
    cell: CellConfig = field(default_factory=CellConfig)
    beads: Material = field(default_factory=Material)
    bonds: BondMaterial = field(default_factory=BondMaterial)
    packing: PackingConfig = field(default_factory=PackingConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    loading: LoadingConfig = field(default_factory=LoadingConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    dvv: DvvConfig = field(default_factory=DvvConfig)

    def section(self, name: str) -> dict:
        """One section as a plain dict, without its :data:`RESOURCE_LIMIT_KEYS` (hashed
        to decide whether a stage re-runs)."""
        return {k: v for k, v in to_dict(getattr(self, name)).items()
                if f"{name}.{k}" not in RESOURCE_LIMIT_KEYS}

    def to_toml(self) -> str:
        """The full configuration as TOML text."""
        return dumps_toml(to_dict(self))


# ----------------------------------------------------------------------------- presets

PAPER_X_STATES = (0.0, 0.004, 0.008, 0.012, 0.0165, 0.0217)
# adaptmesh on |D^p| every 20 load steps (0.4 % of strain at the paper's increment): four
# to five re-meshes over a paper loading, each after the plastic zones have moved on.
PAPER_ADAPT_EVERY = 20

PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    # Every value the paper gives (Table 1, sections 2.1-2.3, 3.1).
    "paper": {"loading.adapt_every": PAPER_ADAPT_EVERY},
    # Section 4: compression along x to 2.17 %, probed along x and y at six steps.
    "paper-x": {
        "name": "paper-x",
        "loading.axis": "x",
        "loading.final_strain": 0.0217,
        "loading.n_steps": 109,
        "loading.states": PAPER_X_STATES,
        "loading.adapt_every": PAPER_ADAPT_EVERY,
        # the loading took 2 h 36 min wall on a 2-core machine (docs/performance.md), and
        # longer beside other jobs: the default 4-hour limit leaves too little margin
        "loading.timeout_s": 12 * 3600.0,
        "probe.frequencies_MHz": (0.15,),
        "probe.directions": ("x", "y"),
    },
    # A sample small enough for the whole pipeline in a few minutes.
    "small": {
        "name": "small",
        "cell.width": 6.0,
        "cell.height": 3.0,
        "packing.n_beads": 21,
        "packing.n_bonds": 40,
        # a 21-bead cell jams at the paper's 77.2 % only with target gaps up to 25 µm
        # (24 seeds of 24 pack; with the paper's 60 µm, 4 of 11 seeds fail)
        "packing.g_max": 0.025,
        "mesh.h_fine": 0.03,
        "mesh.h_coarse": 0.15,
        "mesh.h_wave": 0.08,
        "loading.n_steps": 40,
        "loading.states": (0.0, 0.002, 0.004, 0.008, 0.012, 0.0158),
        "loading.adapt_every": 0,
        "loading.checkpoint_every": 5,
        "probe.n_receivers": 200,
        "probe.frequencies_MHz": (0.75, 1.5),
        "probe.snapshots_us": (0.6, 0.9),
    },
    # A homogeneous rectangle of bond material: verification against analytic solutions.
    "block": {
        "name": "block",
        "cell.width": 2.0,
        "cell.height": 1.0,
        "packing.kind": "block",
        "packing.n_beads": 0,
        "packing.n_bonds": 0,
        "mesh.h_fine": 0.1,
        "mesh.h_coarse": 0.1,
        "mesh.h_wave": 0.05,
        "loading.final_strain": 0.06,
        "loading.n_steps": 60,
        "loading.states": (0.0, 0.03, 0.06),
        "loading.viscosity_MPa": 0.0,   # the analytic solutions are rate-independent
        "loading.adapt_every": 0,
        "probe.n_receivers": 100,
        "probe.frequencies_MHz": (1.5,),
    },
}

PRESETS = tuple(PRESET_OVERRIDES)
# The preset of a command that names none (nor a config file, nor a run directory): the
# one that runs in minutes. ``paper`` and ``paper-x`` take hours and are asked for by name.
DEFAULT_PRESET = "small"


def preset(name: str) -> RunConfig:
    """The configuration of a named preset (``small``, ``paper``, ``paper-x``, ``block``)."""
    if name not in PRESET_OVERRIDES:
        raise ConfigError("preset", name, "one of " + ", ".join(PRESETS))
    cfg = RunConfig()
    for key, value in PRESET_OVERRIDES[name].items():
        cfg = with_value(cfg, key, value)
    return cfg


# ----------------------------------------------------------------------------- dict / TOML


def to_dict(obj: Any) -> Any:
    """A dataclass tree as nested dicts (tuples become lists)."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def _coerce(key: str, hint: Any, value: Any) -> Any:
    """Check a TOML / command-line value against the field's declared type.

    Strict: a boolean is ``true`` or ``false`` (never 1 or ``[0]``), an integer is an
    integer (never ``true`` or 3.5), a real is an integer or a real, a string is a string.
    A tuple field takes a list, or one value standing for a list of one.
    """
    origin = getattr(hint, "__origin__", None)
    name = getattr(hint, "__name__", str(hint))
    if origin is tuple:
        (inner, *_rest) = hint.__args__
        if not isinstance(value, (list, tuple)):
            value = [value]
        return tuple(_coerce(key, inner, v) for v in value)
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
    elif hint is str:
        ok = isinstance(value, str)
    else:
        ok = True
    if not ok:
        shown = {"bool": "a boolean (true or false)", "int": "an integer",
                 "float": "a number", "str": "a string"}.get(name, f"a value of type {name}")
        raise ConfigError(key, value, shown)
    return value


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from nested dicts; unknown keys are errors."""
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(dotted, value, "one of " + ", ".join(sorted(names)))
        hint = hints[key]
        if is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(dotted, value, f"a table of {hint.__name__} keys")
            kwargs[key] = from_dict(hint, value, dotted + ".")
        else:
            kwargs[key] = _coerce(dotted, hint, value)
    return cls(**kwargs)


def with_value(cfg: Any, dotted: str, value: Any, _full: str | None = None) -> Any:
    """A copy of ``cfg`` with ``dotted`` (e.g. ``packing.seed``) set to ``value``."""
    full = _full or dotted
    head, _, rest = dotted.partition(".")
    names = {f.name: f for f in fields(cfg)}
    if head not in names:
        raise ConfigError(full, value, "a key among " + ", ".join(sorted(names)))
    current = getattr(cfg, head)
    if rest:
        if not is_dataclass(current):
            raise ConfigError(full, value, f"{head} has no sub-keys")
        return dataclasses.replace(cfg, **{head: with_value(current, rest, value, full)})
    if is_dataclass(current):
        raise ConfigError(full, value, f"a key inside [{head}]")
    hint = get_type_hints(type(cfg))[head]
    return dataclasses.replace(cfg, **{head: _coerce(full, hint, value)})


def parse_override(text: str) -> tuple[str, Any]:
    """Split ``key=value``; the value is read as TOML when it parses, else as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError("--set", text, "key=value, e.g. packing.seed=3")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dumps_toml(data: dict, _prefix: str = "") -> str:
    """Nested dicts of scalars and lists as TOML (tables after the plain keys)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in data.items():
        if isinstance(v, dict):
            out += f"\n[{_prefix}{k}]\n" + dumps_toml(v, f"{_prefix}{k}.")
    return out


# ----------------------------------------------------------------------------- validation


def _check(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(key, value, allowed)


def _validate_cycles(ld: LoadingConfig) -> None:
    """The unload-reload cycles: strains on distinct load steps, a bottom above zero."""
    inc = ld.final_strain / ld.n_steps
    for c in ld.cycles:
        _check(0 < c <= ld.final_strain + 1e-12, "loading.cycles", list(ld.cycles),
               f"strains in (0, final_strain = {ld.final_strain}]")
    _check(list(ld.cycles) == sorted(set(ld.cycles)), "loading.cycles", list(ld.cycles),
           "increasing, without repeats")
    steps = [max(1, round(c / inc)) for c in ld.cycles]
    _check(len(set(steps)) == len(steps), "loading.cycles", list(ld.cycles),
           f"strains at least one load increment ({inc:.6g}) apart")
    _check(0 <= ld.cycle_unload_fraction < 1, "loading.cycle_unload_fraction",
           ld.cycle_unload_fraction, "0 <= value < 1")
    smallest = min(ld.cycles, default=ld.final_strain)
    _check(0 <= ld.cycle_unload_strain < smallest, "loading.cycle_unload_strain",
           ld.cycle_unload_strain, f"0 (no cap) <= value < the smallest cycle strain "
           f"({smallest})")
    _check(2 <= ld.cycle_unload_steps <= 100, "loading.cycle_unload_steps",
           ld.cycle_unload_steps, "2 to 100")
    _check(1 <= ld.cycle_reload_steps <= 100, "loading.cycle_reload_steps",
           ld.cycle_reload_steps, "1 to 100")


def _validate_material(m: Material, key: str) -> None:
    _check(m.rho > 0, f"{key}.rho", m.rho, "> 0 kg/m³")
    _check(m.E_GPa > 0, f"{key}.E_GPa", m.E_GPa, "> 0 GPa")
    _check(-1 < m.nu < 0.5, f"{key}.nu", m.nu, "-1 < nu < 0.5")


# The densest packing of disks in the plane (hexagonal); polydisperse packers reach less.
MAX_PACKING_FRACTION = 0.85


# A run's name is written into file names and into its programs' comments: a safe alphabet.
RUN_NAME_RE = re.compile(r"[A-Za-z0-9._-]{1,64}")
# The largest integer any key takes (HDF5 attributes and FreeFEM's integers are 64-bit).
MAX_INT = 2**63 - 1
# Resident memory of a loading program per P2 dof of its initial mesh, bytes: `paper` on
# seed 1 held 7.6 GiB by 1.52 % (1.11 M dofs at the start, 1.24 M after its re-meshes, the
# contact pairs and MUMPS's fill of the loaded tangent), seed 4 7.7 GiB by 1.54 %.
LOADING_BYTES_PER_DOF = 7500.0
# Memory of a wave program per P2 dof of its mesh, bytes: a `paper` probe held 3.3 GiB on
# its 796k-dof wave mesh (both meshes in memory while the state is carried over), rounded
# up.
WAVE_BYTES_PER_DOF = 5000.0
# Triangles per unit area of a mesh of size h: 1 / (area of an equilateral triangle).
TRIANGLES_PER_H2 = 4 / math.sqrt(3)
# P2 vector degrees of freedom per triangle: 2 components × (vertices + edges) ≈ 2 × 2.
DOFS_PER_TRIANGLE = 4.0
# The triangles the beads' grading adds around a bond's meshed neck, per triangle of the
# neck itself (:func:`neck_triangles`): the one constant of the loading mesh's estimate,
# fitted to the meshes of `small` (seed 1: 1, 2 and 4 elements across) and `paper` (seeds
# 1 and 2 at 2 across, seed 1 at 3), whose P2 dofs the estimate then gives within -21 to
# +14 % (`tests/test_meshing.py`).
NECK_GRADING = 0.5
# Share of the cell refined to the bond size in the wave mesh (the bonds and the grading
# around them): the paper mesh's 121k triangles at h_wave = 0.12 mm and factor 0.3.
WAVE_REFINED_SHARE = 0.136
# Largest share of this machine's memory a run may plan to use.
MEMORY_SHARE = 0.8
# A week, s: the longest a single FreeFEM program may be allowed to run.
MAX_TIMEOUT_S = 7 * 24 * 3600.0

TIME_LIMIT_KEYS = frozenset({"loading.timeout_s", "loading.silence_timeout_s",
                             "probe.timeout_s"})
"""Settings that bound how long a program may run and change none of its results: they are
left out of the stages' cache keys and of the comparison that keeps a run directory to its
configuration, so a run stopped by a limit goes on, with a longer one, from where it was."""

RESOURCE_LIMIT_KEYS = TIME_LIMIT_KEYS | {"loading.memory_share"}
"""Settings that bound what a program may use, time or memory, and change none of its
results: left out of the stages' cache keys and of the run directory's configuration
check, like :data:`TIME_LIMIT_KEYS`."""


def machine_memory_bytes() -> float:
    """Physical memory of this machine, bytes (what the size checks compare with)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 16 * 2.0**30


def leaves(obj: Any, prefix: str = ""):
    """Every leaf of a configuration tree: ``(dotted key, value)`` pairs, in field order."""
    for f in fields(obj):
        value = getattr(obj, f.name)
        if is_dataclass(value):
            yield from leaves(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", value


def _check_values(cfg: RunConfig) -> None:
    """Every real finite, every integer within 64 bits, every string printable ASCII."""
    for key, value in leaves(cfg):
        for v in (value if isinstance(value, tuple) else (value,)):
            if isinstance(v, float):
                _check(math.isfinite(v), key, value, "a finite number")
            elif isinstance(v, int) and not isinstance(v, bool):
                _check(-MAX_INT <= v <= MAX_INT, key, value, f"an integer of magnitude "
                       f"<= {MAX_INT}")
            elif isinstance(v, str):
                _check(v.isascii() and v.isprintable(), key, value,
                       "printable ASCII characters")
    _check(bool(RUN_NAME_RE.fullmatch(cfg.name)), "name", cfg.name,
           "1 to 64 characters among A-Z a-z 0-9 . _ - (it names files and is written into "
           "the programs)")


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2.0**30:.3g} GiB"


def neck_triangles(cfg: RunConfig) -> float:
    """Triangles of the bonds' necks meshed finer than ``mesh.h_fine``, before any mesh.

    A bond between beads of the mean radius R with the gap g is t(x) = g + x²/R thick at
    the distance x from its axis. Where t < n h_fine (n = ``mesh.bond_elements_across``)
    the mesher sizes its elements t/n, so that neck holds TRIANGLES_PER_H2 n² ∫ dx / t
    = TRIANGLES_PER_H2 n² 2 √(R/g) arctan √(n h_fine / g − 1) triangles. The gaps are
    uniform in [``g_min``, ``g_max``], as the packer draws them; the beads' grading
    around each neck is :data:`NECK_GRADING` times its triangles.

    Returns
    -------
    float
        Triangles, of all ``packing.n_bonds`` bonds, the grading included.
    """
    p, m = cfg.packing, cfg.mesh
    n, radius = m.bond_elements_across, 0.5 * (p.r_min + p.r_max)
    gaps = [p.g_min + (p.g_max - p.g_min) * (k + 0.5) / 256 for k in range(256)]
    per_bond = sum(2 * math.sqrt(radius / g) * math.atan(math.sqrt(max(n * m.h_fine / g - 1,
                                                                       0.0)))
                   for g in gaps) / len(gaps)
    return (1 + NECK_GRADING) * p.n_bonds * TRIANGLES_PER_H2 * n**2 * per_bond


def estimated_sizes(cfg: RunConfig) -> dict[str, float]:
    """Rough sizes of a run, from the configuration alone (before any mesh exists).

    Returns
    -------
    dict
        ``loading_dofs``, ``wave_dofs`` (P2 vector: the wave mesh's, or with
        ``probe.mesh_source = "state"`` the larger of it and the loading mesh, on which the
        waves then run; the mesh stage makes ``mesh/wave.msh`` either way), ``wave_steps``
        (time steps of the longest probe), ``trace_bytes`` (one probe's records),
        ``snapshot_bytes``, and
        ``loading_bytes`` / ``wave_bytes``: the memory of the largest FreeFEM process of
        each stage (:data:`LOADING_BYTES_PER_DOF`, :data:`WAVE_BYTES_PER_DOF`).
    """
    c, m, p = cfg.cell, cfg.mesh, cfg.packing
    area = c.width * c.height
    if p.kind == "block":
        tri_load = TRIANGLES_PER_H2 * area / m.h_fine**2
    else:
        bond_area = p.packing_fraction * p.bond_bead_area_ratio * area
        r_mean = 0.5 * (p.r_min + p.r_max)
        periphery = min(area, p.n_beads * 2 * math.pi * r_mean * m.grading_distance)
        tri_load = TRIANGLES_PER_H2 * (bond_area / m.h_fine**2
                                       + periphery / (m.periphery_factor * m.h_fine)**2
                                       + area / m.h_coarse**2) + neck_triangles(cfg)
    pr = cfg.probe
    tri_wave = TRIANGLES_PER_H2 * area / m.h_wave**2 * (
        1 + WAVE_REFINED_SHARE / m.wave_bond_factor**2)
    if pr.mesh_source == "state":        # the waves run on the loading meshes
        tri_wave = max(tri_wave, tri_load)
    fmin, fmax = min(pr.frequencies_MHz), max(pr.frequencies_MHz)
    dt = pr.dt_us or 1 / (40 * fmax)
    duration = pr.duration_us or (3 * max(c.width, c.height) / cfg.bonds.cp + 2 / fmin)
    steps = duration / dt
    wave_dofs = DOFS_PER_TRIANGLE * tri_wave
    return {
        "loading_dofs": DOFS_PER_TRIANGLE * tri_load,
        "wave_dofs": wave_dofs,
        "wave_steps": steps,
        "trace_bytes": 8.0 * 2 * pr.n_receivers * steps,
        "snapshot_bytes": 8.0 * wave_dofs * len(pr.snapshots_us),
        "loading_bytes": LOADING_BYTES_PER_DOF * DOFS_PER_TRIANGLE * tri_load,
        "wave_bytes": WAVE_BYTES_PER_DOF * wave_dofs,
    }


def _check_sizes(cfg: RunConfig) -> None:
    """Refuse a configuration whose estimated memory exceeds this machine's."""
    budget = MEMORY_SHARE * machine_memory_bytes()
    est = estimated_sizes(cfg)
    m = cfg.mesh
    have = f"{MEMORY_SHARE:.0%} of this machine's {_gib(machine_memory_bytes())}"
    # the loading program is also held to its own limit (loading.memory_share)
    share = min(MEMORY_SHARE, cfg.loading.memory_share)
    _check(est["loading_bytes"] <= share * machine_memory_bytes(), "mesh.h_fine", m.h_fine,
           f"a loading mesh that fits in memory: about {est['loading_dofs']:.3g} P2 dofs, "
           f"{_gib(est['loading_bytes'])} at {LOADING_BYTES_PER_DOF:.0f} B a dof, against "
           f"{share:.0%} of this machine's {_gib(machine_memory_bytes())} (coarser "
           "mesh.h_fine / h_coarse, a smaller cell, or a larger loading.memory_share)")
    _check(est["wave_bytes"] + est["trace_bytes"] + est["snapshot_bytes"] <= budget,
           "mesh.h_wave" if est["wave_bytes"] > est["trace_bytes"] else "probe.n_receivers",
           m.h_wave if est["wave_bytes"] > est["trace_bytes"] else cfg.probe.n_receivers,
           f"a probe that fits in memory: about {est['wave_dofs']:.3g} P2 dofs "
           f"({_gib(est['wave_bytes'])}), {est['wave_steps']:.3g} time steps of "
           f"{cfg.probe.n_receivers} receivers ({_gib(est['trace_bytes'])} of records) and "
           f"{len(cfg.probe.snapshots_us)} snapshots ({_gib(est['snapshot_bytes'])}), "
           f"against {have}")


def _check_bounds(cfg: RunConfig) -> None:
    """The upper (and lower) bounds of the keys the section checks leave open."""
    for key, mat in (("beads", cfg.beads), ("bonds", cfg.bonds)):
        _check(mat.rho <= 1e5, f"{key}.rho", mat.rho, "<= 1e5 kg/m³ (osmium is 22600)")
        _check(mat.E_GPa <= 1e4, f"{key}.E_GPa", mat.E_GPa, "<= 1e4 GPa (diamond is 1.2e3)")
    b = cfg.bonds
    _check(b.yield_MPa <= b.E, "bonds.yield_MPa", b.yield_MPa,
           f"<= the bonds' Young's modulus, {b.E:g} MPa (a yield strain below 1)")
    _check(b.eps_p_max <= 10, "bonds.eps_p_max", b.eps_p_max, "<= 10")
    p = cfg.packing
    _check(0 <= p.seed <= MAX_INT, "packing.seed", p.seed, f"0 to {MAX_INT}")
    _check(0 <= p.n_beads <= 100_000, "packing.n_beads", p.n_beads, "0 to 100000")
    _check(0 <= p.n_bonds <= 300_000, "packing.n_bonds", p.n_bonds, "0 to 300000")
    _check(p.wall_contact_gap <= p.r_max, "packing.wall_contact_gap", p.wall_contact_gap,
           f"<= packing.r_max = {p.r_max} mm")
    side = min(cfg.cell.width, cfg.cell.height)
    m = cfg.mesh
    for key in ("h_wave", "grading_distance"):
        _check(getattr(m, key) <= side / 4, f"mesh.{key}", getattr(m, key),
               f"<= a quarter of the smaller cell side ({side / 4} mm)")
    for key in ("periphery_factor", "wave_grading"):
        _check(getattr(m, key) <= 100, f"mesh.{key}", getattr(m, key), "<= 100")
    ld = cfg.loading
    _check(ld.n_steps <= 100_000, "loading.n_steps", ld.n_steps,
           "<= 100000 (at the paper's median 20 CPU-s a step, 23 CPU-days)")
    _check(ld.viscosity_MPa <= 1e4, "loading.viscosity_MPa", ld.viscosity_MPa, "<= 1e4 MPa")
    _check(ld.adapt_every <= ld.n_steps, "loading.adapt_every", ld.adapt_every,
           f"<= loading.n_steps = {ld.n_steps}")
    _check(ld.max_iterations <= 10_000, "loading.max_iterations", ld.max_iterations,
           "<= 10000")
    _check(ld.checkpoint_every <= ld.n_steps, "loading.checkpoint_every",
           ld.checkpoint_every, f"<= loading.n_steps = {ld.n_steps}")
    values = dict(leaves(cfg))
    for key in sorted(TIME_LIMIT_KEYS):
        _check(values[key] <= MAX_TIMEOUT_S, key, values[key],
               f"<= {MAX_TIMEOUT_S:.0f} s (a week)")
    pr = cfg.probe
    _check(pr.n_receivers <= 1_000_000, "probe.n_receivers", pr.n_receivers, "<= 1000000")
    _check(pr.amplitude_MPa <= 1e4, "probe.amplitude_MPa", pr.amplitude_MPa,
           "<= 1e4 MPa (the problem is linear: the amplitude only scales the records)")
    _check(pr.duration_us <= 1e5, "probe.duration_us", pr.duration_us, "<= 1e5 µs")
    _check(len(pr.snapshots_us) <= 100, "probe.snapshots_us", list(pr.snapshots_us),
           "at most 100 times")
    for t in pr.snapshots_us:
        _check(t <= 1e5, "probe.snapshots_us", list(pr.snapshots_us), "times <= 1e5 µs")
    d = cfg.dvv
    _check(d.mwcs_window_us <= 1e5, "dvv.mwcs_window_us", d.mwcs_window_us, "<= 1e5 µs")
    _check(d.mwcs_step_us <= d.mwcs_window_us, "dvv.mwcs_step_us", d.mwcs_step_us,
           f"<= dvv.mwcs_window_us = {d.mwcs_window_us}")
    _check(d.mwcs_fmax_MHz <= 1e3, "dvv.mwcs_fmax_MHz", d.mwcs_fmax_MHz, "<= 1e3 MHz")
    _check(0 <= d.mwcs_smoothing <= 1000, "dvv.mwcs_smoothing", d.mwcs_smoothing,
           "0 to 1000 bins")
    _check(0 <= d.tmin_us <= 1e5, "dvv.tmin_us", d.tmin_us, "0 to 1e5 µs")
    _check(d.tmax_us == 0 or d.tmin_us < d.tmax_us <= 1e5, "dvv.tmax_us", d.tmax_us,
           f"0 (the end of the record), or dvv.tmin_us = {d.tmin_us} < value <= 1e5 µs")
    _check(d.stretching_n <= 1_000_000, "dvv.stretching_n", d.stretching_n, "<= 1000000")


def validate(cfg: RunConfig) -> RunConfig:
    """Reject every invalid value before any computation; return ``cfg`` unchanged.

    Every real must be finite, every integer within 64 bits, every key within its range,
    and the run's estimated memory (:func:`estimated_sizes`) within this machine's.

    Raises
    ------
    ConfigError
        Naming the first invalid key, its value and the allowed range.
    """
    _check_values(cfg)
    c, p, b = cfg.cell, cfg.packing, cfg.bonds
    _check(c.width > 0, "cell.width", c.width, "> 0 mm")
    _check(c.height > 0, "cell.height", c.height, "> 0 mm")
    _check(1e-3 <= c.width <= 1e3 and 1e-3 <= c.height <= 1e3, "cell.width",
           c.width, "1e-3 to 1e3 mm (FreeFEM rejects triangles of area < 1e-8)")
    _validate_material(cfg.beads, "beads")
    _validate_material(b, "bonds")
    _check(b.yield_MPa > 0, "bonds.yield_MPa", b.yield_MPa, "> 0 MPa")
    _check(0 <= b.eps_p_activation < b.eps_p_max, "bonds.eps_p_activation",
           b.eps_p_activation, f"0 <= value < bonds.eps_p_max = {b.eps_p_max}")
    _check(0 <= b.d_max < 1, "bonds.d_max", b.d_max, "0 <= d_max < 1")

    _check(p.kind in ("disks", "block"), "packing.kind", p.kind, '"disks" or "block"')
    _check(p.g_min > 0, "packing.g_min", p.g_min, "> 0 mm")
    if p.kind == "disks":
        _check(p.n_beads >= 2, "packing.n_beads", p.n_beads, ">= 2")
        _check(0 < p.r_min <= p.r_max, "packing.r_min", p.r_min,
               f"0 < r_min <= r_max = {p.r_max} mm")
        _check(2 * p.r_max < min(c.width, c.height), "packing.r_max", p.r_max,
               f"< half the smaller cell side ({min(c.width, c.height) / 2} mm)")
        _check(0.3 <= p.packing_fraction <= MAX_PACKING_FRACTION, "packing.packing_fraction",
               p.packing_fraction, f"0.3 to {MAX_PACKING_FRACTION} (what a packer can reach)")
        _check(p.n_bonds >= 1, "packing.n_bonds", p.n_bonds, ">= 1")
        _check(p.n_bonds <= 3 * p.n_beads, "packing.n_bonds", p.n_bonds,
               f"<= 3 × n_beads = {3 * p.n_beads} (a planar contact network)")
        _check(0 < p.bond_bead_area_ratio <= 0.3, "packing.bond_bead_area_ratio",
               p.bond_bead_area_ratio, "0 < value <= 0.3")
        _check(p.g_min < p.g_max < p.r_min, "packing.g_max", p.g_max,
               f"g_min = {p.g_min} mm < value < r_min = {p.r_min} mm")
        _check(10 <= p.bond_contact_angle <= 40, "packing.bond_contact_angle",
               p.bond_contact_angle, "10 to 40 degrees (contact arcs up to 44° need "
               "angles below 46°; below 10° the cement wedge is a sliver)")
        _check(0 <= p.bond_clearance < p.r_min / 2, "packing.bond_clearance",
               p.bond_clearance, f"0 <= value < r_min/2 = {p.r_min / 2} mm")
        _check(0 <= p.wall_cut < p.r_min / 2, "packing.wall_cut", p.wall_cut,
               f"0 <= value < r_min/2 = {p.r_min / 2} mm")
        _check(p.wall_contact_gap >= 0, "packing.wall_contact_gap", p.wall_contact_gap,
               ">= 0 mm")
        _check(0 < p.wall_contact_fraction <= 1, "packing.wall_contact_fraction",
               p.wall_contact_fraction, "0 < value <= 1")
        # The bead areas must fit: the rescaled radii stay within the drawn range.
        mean_area = math.pi * (p.r_min**2 + p.r_min * p.r_max + p.r_max**2) / 3
        implied = p.n_beads * mean_area / (c.width * c.height)
        _check(0.5 * p.packing_fraction <= implied <= 1.5 * p.packing_fraction,
               "packing.n_beads", p.n_beads,
               f"about {round(p.packing_fraction * c.width * c.height / mean_area)} beads "
               f"of radius {p.r_min}-{p.r_max} mm fill {p.packing_fraction:.3f} of the cell")

    m = cfg.mesh
    for key in ("h_fine", "h_coarse", "h_wave", "grading_distance", "periphery_factor",
                "wave_grading"):
        _check(getattr(m, key) > 0, f"mesh.{key}", getattr(m, key), "> 0 mm")
    _check(m.h_fine <= m.h_coarse, "mesh.h_fine", m.h_fine, f"<= mesh.h_coarse = {m.h_coarse}")
    _check(0 < m.wave_bond_factor <= 1, "mesh.wave_bond_factor", m.wave_bond_factor,
           "0 < value <= 1")
    for key in ("bond_elements_across", "wave_bond_elements_across"):
        _check(1 <= getattr(m, key) <= 20, f"mesh.{key}", getattr(m, key), "1 to 20")
    _check(m.h_coarse <= min(c.width, c.height) / 4, "mesh.h_coarse", m.h_coarse,
           f"<= a quarter of the smaller cell side ({min(c.width, c.height) / 4} mm)")

    ld = cfg.loading
    _check(ld.axis in ("x", "y"), "loading.axis", ld.axis, '"x" or "y"')
    # Beyond ~10 % the ALE mesh motion of 0.01-mm bonds inverts triangles between remeshes.
    _check(0 < ld.final_strain <= 0.10, "loading.final_strain", ld.final_strain,
           "0 < value <= 0.10 (what the mesh motion can bear)")
    _check(ld.n_steps >= 1, "loading.n_steps", ld.n_steps, ">= 1")
    _check(ld.final_strain / ld.n_steps <= 1e-3, "loading.n_steps", ld.n_steps,
           f">= {math.ceil(ld.final_strain / 1e-3)} (strain increment <= 1e-3)")
    for s in ld.states:
        _check(0 <= s <= ld.final_strain + 1e-12, "loading.states", list(ld.states),
               f"strains in [0, final_strain = {ld.final_strain}]")
    _check(list(ld.states) == sorted(set(ld.states)), "loading.states", list(ld.states),
           "increasing, without repeats")
    _validate_cycles(ld)
    _check(ld.von_mises in ("sqrt3/2", "sqrt2/3"), "loading.von_mises", ld.von_mises,
           '"sqrt3/2" or "sqrt2/3"')
    _check(ld.viscosity_MPa >= 0, "loading.viscosity_MPa", ld.viscosity_MPa,
           ">= 0 MPa (0: rate-independent)")
    _check(ld.adapt_every >= 0, "loading.adapt_every", ld.adapt_every, ">= 0")
    _check(0 < ld.adapt_ratio <= 1, "loading.adapt_ratio", ld.adapt_ratio, "0 < value <= 1")
    _check(0 <= ld.erosion_max_fraction < 0.1, "loading.erosion_max_fraction",
           ld.erosion_max_fraction, "0 <= value < 0.1")
    _check(ld.max_iterations >= 1, "loading.max_iterations", ld.max_iterations, ">= 1")
    _check(0 < ld.tolerance < 1, "loading.tolerance", ld.tolerance, "0 < value < 1")
    _check(ld.checkpoint_every >= 1, "loading.checkpoint_every", ld.checkpoint_every, ">= 1")
    _check(ld.timeout_s > 0, "loading.timeout_s", ld.timeout_s, "> 0 s")
    _check(ld.silence_timeout_s > 0, "loading.silence_timeout_s", ld.silence_timeout_s,
           "> 0 s")
    _check(0 < ld.memory_share <= 1, "loading.memory_share", ld.memory_share,
           "0 < value <= 1 (a share of this machine's memory)")

    pr = cfg.probe
    _check(len(pr.frequencies_MHz) >= 1, "probe.frequencies_MHz", list(pr.frequencies_MHz),
           "at least one frequency")
    for f in pr.frequencies_MHz:
        _check(0 < f <= 20, "probe.frequencies_MHz", list(pr.frequencies_MHz),
               "frequencies in (0, 20] MHz")
    for d in pr.directions:
        _check(d in ("x", "y"), "probe.directions", list(pr.directions), '"x" and/or "y"')
    _check(len(pr.directions) >= 1, "probe.directions", list(pr.directions), "at least one")
    for pol in pr.polarisations:
        _check(pol in ("P", "S"), "probe.polarisations", list(pr.polarisations),
               '"P" and/or "S"')
    _check(len(pr.polarisations) >= 1, "probe.polarisations", list(pr.polarisations),
           "at least one")
    _check(len(set(pr.polarisations)) == len(pr.polarisations), "probe.polarisations",
           list(pr.polarisations), "each at most once")
    _check(pr.n_receivers >= 2, "probe.n_receivers", pr.n_receivers, ">= 2")
    _check(pr.amplitude_MPa > 0, "probe.amplitude_MPa", pr.amplitude_MPa, "> 0 MPa")
    _check(pr.dt_us >= 0, "probe.dt_us", pr.dt_us, ">= 0 µs (0: automatic)")
    _check(pr.duration_us >= 0, "probe.duration_us", pr.duration_us, ">= 0 µs (0: automatic)")
    _check(pr.mesh_source in MESH_SOURCES, "probe.mesh_source", pr.mesh_source,
           " or ".join(map(repr, MESH_SOURCES)))
    for t in pr.snapshots_us:
        _check(t >= 0, "probe.snapshots_us", list(pr.snapshots_us), "times >= 0 µs")
    fmax = max(pr.frequencies_MHz)
    if pr.dt_us > 0:
        _check(pr.dt_us <= 1 / (8 * fmax), "probe.dt_us", pr.dt_us,
               f"<= 1/(8 f_max) = {1 / (8 * fmax):.4g} µs (8 steps per period)")

    d = cfg.dvv
    _check(d.mwcs_window_us > 0, "dvv.mwcs_window_us", d.mwcs_window_us, "> 0 µs")
    _check(0 < d.mwcs_step_us, "dvv.mwcs_step_us", d.mwcs_step_us, "> 0 µs")
    _check(0 <= d.mwcs_fmin_MHz < d.mwcs_fmax_MHz, "dvv.mwcs_fmin_MHz", d.mwcs_fmin_MHz,
           f"0 <= value < dvv.mwcs_fmax_MHz = {d.mwcs_fmax_MHz}")
    _check(0 <= d.mwcs_min_coherence < 1, "dvv.mwcs_min_coherence", d.mwcs_min_coherence,
           "0 <= value < 1")
    _check(0 < d.stretching_max < 0.5, "dvv.stretching_max", d.stretching_max,
           "0 < value < 0.5")
    _check(d.stretching_n >= 3, "dvv.stretching_n", d.stretching_n, ">= 3")
    _check(0 < d.tof_threshold <= 1, "dvv.tof_threshold", d.tof_threshold, "0 < value <= 1")
    _check(0 < d.tof_half_window <= 0.25, "dvv.tof_half_window", d.tof_half_window,
           "0 < value <= 0.25 periods")
    _check_bounds(cfg)
    _check_sizes(cfg)
    return cfg


def load_config(preset_name: str | None = None, path: str | Path | None = None,
                overrides: list[str] | tuple[str, ...] = ()) -> RunConfig:
    """Preset, then a TOML file, then ``key=value`` overrides; validated.

    Parameters
    ----------
    preset_name : str or None
        Starting preset; None is :data:`DEFAULT_PRESET` (``small``: the paper-scale
        presets take hours, and are only ever run when asked for by name).
    path : path-like, optional
        A TOML file written by ``cemgran config`` (or by hand, any subset of keys).
    overrides : sequence of str
        ``dotted.key=value`` strings, applied in order.
    """
    cfg = preset(preset_name or DEFAULT_PRESET)
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError("--config", str(path), "an existing TOML file")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("--config", str(path), f"valid TOML ({exc})") from None
        base = to_dict(cfg)
        merge_tables(base, data)
        cfg = from_dict(RunConfig, base)
    for text in overrides:
        key, value = parse_override(text)
        cfg = with_value(cfg, key, value)
    return validate(cfg)


def merge_tables(base: dict, new: dict) -> None:
    """Merge nested dict ``new`` into ``base`` in place (``new``'s values win)."""
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            merge_tables(base[k], v)
        else:
            base[k] = v


def state_name(strain: float) -> str:
    """The name of the state stored at ``strain``: ``initial`` or e.g. ``e0.0051``."""
    return "initial" if strain == 0 else f"e{strain:.4f}"
