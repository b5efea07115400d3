"""Quasi-static edometric loading: render and run the FreeFEM program, store loading.h5.

The FreeFEM side (``templates/quasistatic.edp.j2`` with ``edp/mechanics.idp``,
``edp/stepcontrol.idp``, ``edp/remesh.idp``, ``edp/loading_io.idp``) integrates the
paper's model (section 2.3 and the Appendix): hypo-elastic Jaumann-rate grains, von
Mises plastic bonds with Lemaitre damage d = dp(εp), updated on a mesh that moves with the
material (ALE) and is re-meshed with ``adaptmesh`` on the plastic strain rate. This module
renders it, runs it through :func:`cemgran.freefem.run`, parses what it writes and stores
``DIR/loading.h5``:

``curve/strain, stress, d_ave, packing_fraction, n_plastic_bonds, n_damaged_bonds, area``
    one row per load step from the initial state, against the dimension scale ``strain``
    (``stress`` = −F/L in MPa, tension positive as every stress of the file: the paper's
    σ_macro is ``-stress``, :func:`cemgran.store.macro_stress`); the solver's counters
    (``iterations``, ``residual``...) one row per load step against the scale ``step``;
    with ``loading.cycles``, ``curve/branch`` (0 loading, 1 unloading, 2 reloading) and
    ``curve/cycle`` say which rows are a cycle's (:func:`cycle_schedule`,
    ``docs/cycles.md``): the rows with ``branch == 0`` are the monotonic curve;
``states/<name>``
    the deformed mesh with its regions, P1dc damage, plastic strain and stress, and the
    damage integral of every bond; the attributes ``crossing_vertices`` (free-surface
    vertices inside another body, :func:`body_crossings`) and ``junctions_folded``,
    ``junction_void_min_deg`` (:func:`junction_void_angles`); beside it
    ``DIR/loading/states/<name>/{mesh.msh, damage.txt}`` (the wave stage's input) and a
    binary ``state.vtu`` for ParaView, all of them in the series
    ``DIR/loading/states.pvd`` (time = the strain). Each has the attributes ``branch``
    and ``cycle`` of its step; with ``loading.cycle_bottom_states`` the bottom of a cycle
    is stored too, as ``<state>-bottom`` at the strain it reached;

``contact/first_step, bodies``
    the pairs of bodies (region tags: beads from 1, bonds from 100001) that came into
    contact, each once, from its first step; the root attributes ``contact_body_pairs``
    (how many), ``contact_bead_pairs`` (of them, bead against bead) and, with the run's
    ``packing.h5``, ``contact_own_bead_pairs`` (a bond against one of its own beads: its
    free surface folded onto that bead).

Every dataset with a unit has a ``units`` attribute (``"1"``: a dimensionless fraction);
the root attribute ``stress_sign`` says the convention (``"tension positive"``).

It also holds :func:`oedometer_analytic`, the analytic plane-strain oedometric response
of a homogeneous block of bond material that the FreeFEM integration is verified against.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from .config import (
    LOADING_BYTES_PER_DOF,
    ConfigError,
    RunConfig,
    machine_memory_bytes,
    state_name,
    validate,
)
from .freefem import EXIT_MEMORY_LIMIT
from .store import (
    STRESS_SIGN,
    atomic_h5,
    atomic_write_text,
    attach_axes,
    provenance,
    require_file,
    set_units,
)

LOGGER = logging.getLogger(__name__)

BOND_TAG0 = 100001
TEMPLATE = "quasistatic.edp.j2"
PROGRAM = "quasistatic.edp"
# The initial mesh beside the program (a hard link to DIR/mesh/loading.msh).
INPUT_MESH = "initial_mesh.msh"

# Columns of the curve rows the FreeFEM program appends to loading/curve.txt.
CURVE_COLUMNS = ("step", "strain", "stress", "d_ave", "packing_fraction", "n_plastic_bonds",
                 "n_damaged_bonds", "area", "nt", "nv", "ndof", "iterations", "residual",
                 "remeshed", "contact_length", "d_int_remesh_change", "bead_area",
                 "d_int", "ep_max", "substeps", "wall_time", "body_contacts", "eroded_area")
# Rows of older programs: without the body contacts and the eroded area, without the latter.
_OLD_CURVE_WIDTHS = (len(CURVE_COLUMNS) - 2, len(CURVE_COLUMNS) - 1)
# The column after them: the row's branch (BRANCH_LOADING, _UNLOADING, _RELOADING, the
# unload-reload cycles). read_curve returns it as "branch"; a row without it (a program
# before the cycles) is a loading row.
CURVE_BRANCH = "branch"


# ----------------------------------------------------------------------------- analytic


def yield_radius_factor(von_mises: str) -> float:
    """Factor c of the yield test |σᴰ| ≤ c·k·(1−d) for a von Mises convention.

    ``"sqrt3/2"``: the standard σ_eq = √(3/2)|σᴰ|, so c = √(2/3);
    ``"sqrt2/3"``: the paper's printed σ_eq = √(2/3)|σᴰ|, so c = √(3/2).
    """
    if von_mises == "sqrt3/2":
        return math.sqrt(2 / 3)
    if von_mises == "sqrt2/3":
        return math.sqrt(3 / 2)
    raise ValueError(f"von_mises = {von_mises!r} is invalid; allowed: 'sqrt3/2' or 'sqrt2/3'")


def damage_law(eps_p, eps_act: float, eps_max: float, d_max: float):
    """The paper's piecewise linear d = dp(εp): 0 below εp_act, d_max beyond εp_max."""
    eps_p = np.asarray(eps_p, dtype=float)
    return np.minimum(d_max, d_max / (eps_max - eps_act) * np.maximum(eps_p - eps_act, 0.0))


def oedometer_analytic(strain, lam: float, mu: float, k: float, von_mises: str = "sqrt3/2",
                       damage: bool = False, eps_act: float = 0.02, eps_max: float = 0.2,
                       d_max: float = 0.8, substeps: int = 20000) -> dict[str, np.ndarray]:
    """Plane-strain oedometric compression of a homogeneous hypo-elastic-plastic block.

    The block is compressed along y between frictionless walls (D = diag(0, −ė, 0),
    D_zz = 0); the Jaumann rate equals the material rate (no spin), so the hypo-elastic
    law integrates in the logarithmic strain e = ln(l0/l) = −ln(1 − ε_macro). Elastic:
    σ_yy = −(λ+2μ)e, σ_xx = σ_zz = −λe, |σᴰ| = (2√6/3)μe. Yield when |σᴰ| = c·k (c from
    :func:`yield_radius_factor`), i.e. e_y = 3ck/(2√6 μ) (= k/2μ for the standard
    convention). Beyond, the deviator stays on the yield circle |σᴰ| = c·k(1−d) along
    N = diag(1, −2, 1)/√6 and the mean stress grows with the damaged bulk modulus:
    dσ_m/de = −K(1−d), K = λ + 2μ/3. The plastic multiplier obeys
    2μ(1−d)(√6/3 − γ') = −c·k·d'(εp)·√(2/3)·γ', with εp' = √(2/3)γ' and d = dp(εp).

    Parameters
    ----------
    strain : array_like
        Macroscopic (engineering) strains Δl/l0, increasing from 0, fractions.
    lam, mu : float
        Undamaged Lamé coefficients, MPa.
    k : float
        Yield limit, MPa.
    von_mises : str
        ``"sqrt3/2"`` or ``"sqrt2/3"``.
    damage : bool
        Whether d = dp(εp) (else d = 0: perfect plasticity).
    eps_act, eps_max, d_max : float
        The damage law.
    substeps : int
        RK4 steps over the strain range (the damage phase is integrated numerically).

    Returns
    -------
    dict
        Arrays at ``strain``: ``stress`` (σ_macro = −σ_yy, MPa, compression positive),
        ``sxx``, ``syy``, ``szz`` (MPa, tension positive), ``q`` (|σᴰ|), ``eps_p``, ``d``,
        and the scalars ``strain_yield`` and ``strain_damage`` (macro strains).
    """
    eps = np.asarray(strain, dtype=float)
    if np.any(eps < 0) or np.any(eps >= 1):
        raise ValueError("strain must lie in [0, 1)")
    c = yield_radius_factor(von_mises)
    K = lam + 2 * mu / 3
    e = -np.log1p(-eps)
    e_y = 3 * c * k / (2 * math.sqrt(6) * mu)
    slope = d_max / (eps_max - eps_act) if damage else 0.0

    def dlaw(ep):
        return float(damage_law(ep, eps_act, eps_max, d_max)) if damage else 0.0

    def rates(ep):
        """(dεp/de, dσ_m/de) on the plastic branch."""
        d = dlaw(ep)
        dprime = slope if (damage and eps_act <= ep < eps_max) else 0.0
        a = 2 * mu * (1 - d)
        den = a - c * k * dprime * math.sqrt(2 / 3)
        if den <= 0:
            raise ValueError(
                f"damage softens faster than the elastic reloading at eps_p = {ep:.4g} "
                f"(2 mu (1-d) = {a:.4g} MPa <= c k d' sqrt(2/3) = {a - den:.4g} MPa): no "
                "homogeneous oedometric solution (snap-back); allowed: a flatter damage law")
        gp = a * math.sqrt(6) / 3 / den
        return math.sqrt(2 / 3) * gp, -K * (1 - d)

    # Integrate the plastic branch on a fine grid of e from e_y, then interpolate.
    e_end = max(float(e.max()), e_y) + 1e-12
    grid = np.linspace(e_y, e_end, max(substeps, 2))
    h = grid[1] - grid[0]
    ep_g = np.zeros_like(grid)
    sm_g = np.zeros_like(grid)
    sm_g[0] = -K * e_y
    for i in range(1, len(grid)):
        y0 = np.array([ep_g[i - 1], sm_g[i - 1]])

        def f(y):
            return np.array(rates(y[0]))

        k1 = f(y0)
        k2 = f(y0 + 0.5 * h * k1)
        k3 = f(y0 + 0.5 * h * k2)
        k4 = f(y0 + h * k3)
        y1 = y0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ep_g[i], sm_g[i] = y1
    plastic = e > e_y
    ep = np.where(plastic, np.interp(e, grid, ep_g), 0.0)
    sm = np.where(plastic, np.interp(e, grid, sm_g), -K * e)
    d = damage_law(ep, eps_act, eps_max, d_max) if damage else np.zeros_like(ep)
    q = np.where(plastic, c * k * (1 - d), 2 * math.sqrt(6) / 3 * mu * e)
    n_yy, n_xx = -2 / math.sqrt(6), 1 / math.sqrt(6)
    syy = sm + n_yy * q
    sxx = sm + n_xx * q
    # Damage starts where εp reaches εp_act: on the undamaged branch εp = (2/3)(e − e_y).
    e_d = e_y + 1.5 * eps_act if damage else math.inf
    return {"stress": -syy, "sxx": sxx, "syy": syy, "szz": sxx.copy(), "q": q,
            "eps_p": ep, "d": d, "strain_yield": 1 - math.exp(-e_y),
            "strain_damage": (1 - math.exp(-e_d)) if damage else math.inf}


# ----------------------------------------------------------------------------- rendering


def state_steps(cfg: RunConfig) -> list[tuple[int, str, float]]:
    """The load steps at which the configured states are stored: ``(step, name, strain)``.

    A state is stored at the load step nearest to its strain (the steps are uniform,
    ``final_strain / n_steps``); the state keeps the configured name and strain, and
    ``states/<name>`` records the step's own strain as ``step_strain``. The step is the
    program's (:func:`program_step`): with cycles, their steps are counted in; a state at
    a cycle strain is the one committed before the cycle unloads.
    """
    ld = cfg.loading
    inc = ld.final_strain / ld.n_steps
    out = []
    for s in ld.states:
        step = min(ld.n_steps, max(0, int(round(s / inc))))
        if s > 0 and step == 0:
            step = 1
        if out and step == out[-1][0]:
            raise ValueError(f"config: loading.states {out[-1][2]} and {s} fall on the same "
                             f"load step (increment {inc:.6g}); allowed: states at least one "
                             "increment apart (or more loading.n_steps)")
        out.append((step, state_name(s), s))
    # Numbered as the program numbers its steps: the cycles' steps come in between.
    return [(program_step(cfg, step), name, s) for step, name, s in out]


# ----------------------------------------------------------------------------- cycles

# The branch codes of the curve's ``branch`` column (loading/curve.txt, curve/branch).
BRANCH_LOADING, BRANCH_UNLOADING, BRANCH_RELOADING = 0, 1, 2
BRANCHES = ("loading", "unloading", "reloading")
BOTTOM_SUFFIX = "-bottom"


@dataclass(frozen=True)
class Cycle:
    """One unload-reload cycle of the loading program's step schedule.

    Attributes
    ----------
    index : int
        Its number, from 0, in ``loading.cycles`` order.
    strain : float
        The configured cycle strain (fraction).
    load_step : int
        The load step (1 to ``n_steps``) after which the cycle runs: the one nearest to
        ``strain``, as for a state.
    start : int
        The program step of that load step: its row and its state are those of a
        monotonic loading, committed before the wall moves back.
    bottom : int
        The program step of the last unloading step (the bottom of the cycle).
    end : int
        The program step of the last reloading step, back at the cycle's wall position.
    """

    index: int
    strain: float
    load_step: int
    start: int
    bottom: int
    end: int

    @property
    def bottom_state(self) -> str:
        """The name of the state stored at the bottom (``e0.0080-bottom``)."""
        return state_name(self.strain) + BOTTOM_SUFFIX


def cycle_schedule(cfg: RunConfig) -> list[Cycle]:
    """The cycles of ``loading.cycles`` placed in the program's step numbering.

    The program numbers every step it takes, load steps and cycle steps alike (the curve's
    ``step`` column, the checkpoints): a cycle after load step k takes the program steps
    right after k's, ``cycle_unload_steps`` down and ``cycle_reload_steps`` up.
    """
    ld = cfg.loading
    inc = ld.final_strain / ld.n_steps
    n_cycle = ld.cycle_unload_steps + ld.cycle_reload_steps
    out = []
    for i, c in enumerate(ld.cycles):
        k = min(ld.n_steps, max(1, int(round(c / inc))))
        start = k + i * n_cycle
        out.append(Cycle(i, float(c), k, start, start + ld.cycle_unload_steps,
                         start + n_cycle))
    return out


def program_step(cfg: RunConfig, load_step: int) -> int:
    """The program step of load step ``load_step`` (0 to ``n_steps``): the load step plus
    the cycle steps taken before it."""
    n_cycle = cfg.loading.cycle_unload_steps + cfg.loading.cycle_reload_steps
    return load_step + n_cycle * sum(c.load_step < load_step for c in cycle_schedule(cfg))


def program_step_count(cfg: RunConfig) -> int:
    """How many steps the loading program takes: the load steps and every cycle's."""
    ld = cfg.loading
    return ld.n_steps + len(ld.cycles) * (ld.cycle_unload_steps + ld.cycle_reload_steps)


def step_branches(cfg: RunConfig) -> tuple[np.ndarray, np.ndarray]:
    """Branch code and cycle index of every program step, indexed by the step (0 to the
    last; step 0 is the initial state): ``(branch, cycle)``, cycle −1 off the cycles."""
    n = program_step_count(cfg)
    branch = np.zeros(n + 1, dtype=np.int64)
    cycle = np.full(n + 1, -1, dtype=np.int64)
    for c in cycle_schedule(cfg):
        branch[c.start + 1:c.bottom + 1] = BRANCH_UNLOADING
        branch[c.bottom + 1:c.end + 1] = BRANCH_RELOADING
        cycle[c.start:c.end + 1] = c.index
    return branch, cycle


def bottom_states(cfg: RunConfig) -> list[tuple[int, str, Cycle]]:
    """The states stored at the bottoms of the cycles, ``(program step, name, cycle)``;
    none unless ``loading.cycle_bottom_states``."""
    if not cfg.loading.cycle_bottom_states:
        return []
    return [(c.bottom, c.bottom_state, c) for c in cycle_schedule(cfg)]


def _labels(run_dir: Path) -> dict:
    path = run_dir / "mesh" / "labels.json"
    if path.is_file():
        return json.loads(path.read_text())
    return {"bonds": [BOND_TAG0], "bond_tag0": BOND_TAG0}


def _option(variable: str, flag: str) -> dict:
    """The metadata of a setting the program reads again from its command line: the
    FreeFEM variable it sets and the ``getARGV`` flag that overrides it when run by hand."""
    return {"program_option": (variable, flag)}


@dataclass(frozen=True)
class SolverSettings:
    """The loading program's solver settings that are not in the configuration: how it
    solves, cuts, re-meshes and touches, with the defaults every run uses. Each becomes a
    value of the template context under its own name (:func:`template_context`); those
    with a ``program_option`` are also read again from the program's command line.

    Attributes
    ----------
    tangent : str
        ``"consistent"``: the algorithmic tangent of the radial return, factorised and
        then reused across iterations and steps until the residual contracts by less
        than ``reuse_rate`` per iteration (or the mesh changes); ``"newton"``: the same
        tangent reassembled and factorised every iteration (full Newton);
        ``"elastic"``: the damaged elastic stiffness, factorised once per step.
    adapt_frac : float
        |Dᵖ| level (fraction of its maximum) above which the adapted mesh is fully refined.
    distort_ratio : float
        A move that shrinks the smallest triangle below this fraction triggers a remesh.
    max_cuts : int
        Halvings of a load step before the run stops with an error.
    penalty_factor : float
        Grain-wall contact penalty, in units of E_beads / h_fine. At 1 a contact
        pressure of 100 MPa penetrates by 100 h/E = 5e-5 mm on the paper's mesh; a stiffer
        penalty (100) makes Newton overshoot at every newly touching node (relative
        residuals of 0.94-0.99 that no halving lowers), where at 1 a halved step converges
        in 4-6 iterations.
    reuse_rate : float
        Contraction factor below which a reused factorisation is kept.
    body_contact : bool
        Contact between the free surfaces of two bodies (beads, bonds; node to segment,
        same penalty as the walls). Without it a cement corner crosses into a bead (on
        the paper preset, 0.75 µm at 1.2 %) and bamg then refuses to save or re-mesh the
        state.
    contact_delta : float
        Search distance of the contact pairs, mm (a free-surface vertex and an edge of
        another body nearer than this at the start of an increment).
    contact_band : float
        Half-width, mm, of the band around the clearance where the contact force is
        rounded off (``edp/contact.idp``'s ``contactBand``); 0 is the unrounded penalty,
        the default: with 0.25 µm the paper preset's step 71, whose pairs switch on and
        off, took 20 Newton iterations instead of 77, but its step 60 (the re-mesh at
        1.2 %) did not converge (the balancing solve stalled at a residual of 0.0085,
        then every halving at 0.96-0.02), where the unrounded law passed
        (``benchmarks/bench_contact_band.py`` from the run's checkpoints,
        ``--bands 0,2.5e-4``).
    contact_max_depth : float
        How deep, mm, a Newton correction may drive a contact node past the clearance
        into another body; a correction that would go deeper is scaled down
        (``edp/contact.idp``, ``ContactLimitStep``). 0: no limit. The program's
        ``-contact-max-depth`` overrides it.
    contact_predict_passes : int
        How many times a Newton correction that would close open contact pairs is solved
        again with those pairs in the tangent and their force extended linearly
        (``edp/contact.idp``, ``ContactPredictedSolve``). 0: never. Where pairs close at
        yielded cement the passes cut a step's Newton iterations several-fold (4 passes:
        5-14 iterations a step where none took 30-62, the same loading restarted from one
        checkpoint with ``-contact-predict 4`` and ``0``). The program's
        ``-contact-predict`` overrides it.
    transfer : str
        How a re-mesh carries the P1dc fields (stress, εᵖ, d): ``"l2"``, the local L2
        projection (``edp/transfer.idp``), or ``"interpolate"``, pointwise at the new dof
        points. On the small preset re-meshed every 10 steps the interpolation raised
        d_ave at 1.58 % from 1.091 % (no re-mesh) to 1.378 %, the projection to 1.157 %.
    erosion_max_events : int
        Erosions of crushed cement (``edp/erosion.idp``) allowed in one load step before
        the step stops as a distorted mesh; their total area is capped by
        ``loading.erosion_max_fraction``.
    tangent_plugin : bool
        The tangent refilled in place by the project's plugin while the mesh topology
        stays (``edp/tangent.idp``), True, the default; False: FreeFEM's varf assembles
        it every time, equal to round-off and 1.86 times slower on the ``small`` loading
        (``benchmarks/bench_loading.py --modes consistent,varf``), for comparisons. The
        program's ``-tangent-plugin`` overrides it.
    initial_damage : float
        Testing: a uniform damage, 0 <= d < 1, given to every bond triangle before the
        first step (0, the default: the undamaged sample), so a homogeneous block's
        unloading modulus can be checked against (1 − d)(λ + 2μ).
    """

    tangent: str = "consistent"
    adapt_frac: float = 0.1
    distort_ratio: float = 0.1
    max_cuts: int = 6
    penalty_factor: float = 1.0
    reuse_rate: float = 0.2
    body_contact: bool = True
    contact_delta: float = 0.01
    contact_band: float = 0.0
    contact_max_depth: float = field(default=0.0,
                                     metadata=_option("contactMaxDepth", "-contact-max-depth"))
    contact_predict_passes: int = field(
        default=4, metadata=_option("contactPredictPasses", "-contact-predict"))
    transfer: str = "l2"
    erosion_max_events: int = 10
    tangent_plugin: bool = field(default=True,
                                 metadata=_option("tangentPlugin", "-tangent-plugin"))
    initial_damage: float = 0.0

    def __post_init__(self):
        checks = {
            "tangent": (self.tangent in ("consistent", "newton", "elastic"),
                        "'consistent', 'newton' or 'elastic'"),
            "adapt_frac": (0 < self.adapt_frac <= 1, "0 < value <= 1"),
            "distort_ratio": (0 < self.distort_ratio < 1, "0 < value < 1"),
            "reuse_rate": (0 < self.reuse_rate < 1, "0 < value < 1"),
            "contact_delta": (self.contact_delta > 0, "> 0 (mm)"),
            "contact_band": (0 <= self.contact_band < 1e-3,
                             "0 <= value < 1e-3 (mm, below the clearance)"),
            "contact_max_depth": (0 <= self.contact_max_depth < 0.01, "0 <= value < 0.01 (mm)"),
            "contact_predict_passes": (isinstance(self.contact_predict_passes, int)
                                       and 0 <= self.contact_predict_passes <= 10,
                                       "an integer from 0 to 10"),
            "transfer": (self.transfer in ("l2", "interpolate"), "'l2' or 'interpolate'"),
            "erosion_max_events": (self.erosion_max_events >= 0, ">= 0"),
            "initial_damage": (0 <= self.initial_damage < 1, "0 <= value < 1"),
        }
        for name, (ok, allowed) in checks.items():
            if not ok:
                raise ValueError(f"{name} = {getattr(self, name)!r} is invalid; allowed: "
                                 f"{allowed}")
        # A real setting given as an integer is still written as a FreeFEM real.
        for f in fields(self):
            if type(f.default) is float:
                object.__setattr__(self, f.name, float(getattr(self, f.name)))

    def context(self) -> dict:
        """Every setting under its own name, and ``program_options``: the settings the
        program reads again from its command line, as ``(name, variable, flag, default)``."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        options = [(f.name, *f.metadata["program_option"], _program_value(values[f.name]))
                   for f in fields(self) if "program_option" in f.metadata]
        return {**values, "program_options": options}


def _program_value(value):
    """A setting as the program's ``getARGV`` reads it: a flag as 0 or 1."""
    return int(value) if isinstance(value, bool) else value


def config_context(section) -> dict:
    """Every scalar field of a configuration section (numbers, flags, strings) under its
    own name: the template's names are the configuration's, with no second list."""
    out = {}
    for f in fields(section):
        value = getattr(section, f.name)
        if isinstance(value, (bool, int, float, str)):
            out[f.name] = value
    return out


def template_context(cfg: RunConfig, run_dir: str | Path, **settings) -> dict:
    """Every value the quasi-static template bakes in, from the configuration.

    Parameters
    ----------
    cfg : RunConfig
    run_dir : path-like
        The run directory (``mesh/loading.msh`` is read from it).
    **settings
        :class:`SolverSettings` fields (an unknown name is a ``TypeError``, a value out of
        range a ``ValueError``).

    Returns
    -------
    dict
        The ``loading`` section's scalar fields and every solver setting under their own
        names, ``program_options``, and the values derived from the configuration (mesh
        labels, Lamé moduli, the contact penalty in MPa/mm, the step tables).
    """
    solver = SolverSettings(**settings)
    run_dir = Path(run_dir).resolve()
    ld, b, g = cfg.loading, cfg.bonds, cfg.beads
    steps = state_steps(cfg) + [(step, name, c.strain) for step, name, c in bottom_states(cfg)]
    labels = _labels(run_dir)
    return dict(
        **config_context(ld),
        **solver.context(),
        run_name=cfg.name,
        # The program runs in its own directory and reads and writes there: no path of the
        # user's is written into it (render_program puts the mesh beside it).
        work_dir=".",
        mesh_file=INPUT_MESH,
        width=float(cfg.cell.width), height=float(cfg.cell.height),
        axis_y=1 if ld.axis == "y" else 0,
        lam_g=float(g.lame_lambda), mu_g=float(g.lame_mu),
        lam_b=float(b.lame_lambda), mu_b=float(b.lame_mu),
        yield_MPa=float(b.yield_MPa), eps_act=float(b.eps_p_activation),
        eps_max=float(b.eps_p_max), d_max=float(b.d_max), damage=bool(b.damage),
        vm_radius=yield_radius_factor(ld.von_mises),
        bond_tag0=int(labels.get("bond_tag0", BOND_TAG0)),
        n_bonds=int(len(labels.get("bonds", [BOND_TAG0]))),
        tangent_mode={"elastic": 0, "newton": 1, "consistent": 2}[solver.tangent],
        h_floor=float(0.5 * ld.adapt_ratio * cfg.mesh.h_fine),
        penalty=float(solver.penalty_factor * g.E / cfg.mesh.h_fine),
        transfer_l2=int(solver.transfer == "l2"),
        state_steps=[s for s, _, _ in steps] or [-1],
        state_names=[n for _, n, _ in steps] or ["none"],
        **cycle_context(cfg),
    )


def cycle_context(cfg: RunConfig) -> dict:
    """The template's values of the step schedule: the program's step count, every step's
    branch code, cycle and rank in its branch (``templates/quasistatic.edp.j2``; how a
    cycle unloads is in the ``loading`` fields, :func:`config_context`)."""
    ld = cfg.loading
    branch, cycle = step_branches(cfg)
    # A step's rank within its branch (1 = the first unloading or reloading step).
    rank = np.zeros_like(branch)
    for c in cycle_schedule(cfg):
        rank[c.start + 1:c.bottom + 1] = np.arange(1, ld.cycle_unload_steps + 1)
        rank[c.bottom + 1:c.end + 1] = np.arange(1, ld.cycle_reload_steps + 1)
    return dict(
        n_program_steps=program_step_count(cfg),
        step_branch=[int(v) for v in branch], step_cycle=[int(v) for v in cycle],
        step_rank=[int(v) for v in rank],
    )


def render_program(cfg: RunConfig, run_dir: str | Path, out: str | Path | None = None,
                   **options) -> tuple[Path, str]:
    """Render ``templates/quasistatic.edp.j2`` into ``DIR/loading/quasistatic.edp``.

    Returns the program path and its sha256 (program and included libraries).
    ``options`` go to :func:`template_context`.
    """
    from .freefem import render

    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "loading" / PROGRAM
    context = template_context(cfg, run_dir, **options)
    result = render(TEMPLATE, out, **context)
    place_input(run_dir / "mesh" / "loading.msh", out.parent / INPUT_MESH)
    for sub in ("states", "ckpt"):   # the program makes its state and checkpoint folders in these
        (out.parent / sub).mkdir(parents=True, exist_ok=True)
    return result


def place_input(src: Path, dest: Path) -> None:
    """Put file ``src`` at ``dest`` (a hard link where possible, else a copy), replacing
    what was there; nothing when ``src`` is missing (a program rendered before its mesh)."""
    if not src.is_file():
        return
    if dest.exists() and os.path.samefile(src, dest):
        return
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dest)


# ----------------------------------------------------------------------------- parsing


def read_curve(path: str | Path) -> dict[str, np.ndarray]:
    """The curve rows written by the program; a repeated step keeps its last row.

    Returns the columns of ``CURVE_COLUMNS`` and ``CURVE_BRANCH``, the rows' branch codes.
    """
    rows: dict[int, list[float]] = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        vals = [float(v) for v in line.split()]
        branch = vals.pop() if len(vals) == len(CURVE_COLUMNS) + 1 else BRANCH_LOADING
        if len(vals) in _OLD_CURVE_WIDTHS:  # written before those columns existed
            vals += [float("nan")] * (len(CURVE_COLUMNS) - len(vals))
        if len(vals) != len(CURVE_COLUMNS):
            continue  # a row cut by a kill
        rows[int(vals[0])] = vals + [branch]
    steps = sorted(rows)
    names = (*CURVE_COLUMNS, CURVE_BRANCH)
    data = np.array([rows[s] for s in steps], dtype=float).reshape(-1, len(names))
    return {name: data[:, i] for i, name in enumerate(names)}


def truncate_curve(path: Path, last_step: int) -> None:
    """Keep the header and the rows of steps <= ``last_step`` (before a resume)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            keep.append(line)
            continue
        parts = line.split()
        if len(parts) in (len(CURVE_COLUMNS), len(CURVE_COLUMNS) + 1) \
                and int(float(parts[0])) <= last_step:
            keep.append(line)
    atomic_write_text(path, "\n".join(keep) + "\n")


@dataclass
class StateFields:
    """One stored state as written by ``WriteSnapshot`` (fields.txt)."""

    strain: float
    vertices: np.ndarray      # (nv, 2) mm
    vertex_label: np.ndarray  # (nv,) smallest label of the boundary edges it ends; 0 inside
    triangles: np.ndarray     # (nt, 3) 0-based
    region: np.ndarray        # (nt,)
    damage: np.ndarray        # (nt, 3) P1dc dofs
    eps_p: np.ndarray         # (nt, 3)
    stress: np.ndarray        # (nt, 3, 4): sxx, syy, sxy, szz (MPa)
    bond_damage: np.ndarray   # (M,) ∫ d over each bond, mm²
    bond_eps_p_max: np.ndarray
    bond_d_max: np.ndarray


def read_state_fields(path: str | Path) -> StateFields:
    """Parse ``states/<name>/fields.txt``; refuse an incomplete file."""
    text = Path(path).read_text().split("\n")
    if "END" not in (t.strip() for t in text[-3:]):
        raise ValueError(f"{path} is incomplete (no END marker)")
    strain = float(text[0].split()[1])
    h = text[1].split()
    nv, nt, nb = int(h[1]), int(h[3]), int(h[5])
    pos = 2
    v = np.loadtxt(text[pos:pos + nv], ndmin=2)
    pos += nv
    t = np.loadtxt(text[pos:pos + nt], ndmin=2).astype(np.int64)
    pos += nt
    ndof = int(text[pos].split()[1])
    pos += 1
    f = np.loadtxt(text[pos:pos + ndof], ndmin=2)
    pos += ndof
    if ndof != 3 * nt:
        raise ValueError(f"{path}: {ndof} P1dc dofs for {nt} triangles")
    pos += 1  # "bonds"
    b = np.loadtxt(text[pos:pos + nb], ndmin=2) if nb else np.zeros((0, 3))
    f = f.reshape(nt, 3, 6)
    return StateFields(strain=strain, vertices=v[:, :2], vertex_label=v[:, 2].astype(int),
                       triangles=t[:, :3], region=t[:, 3], damage=f[:, :, 0],
                       eps_p=f[:, :, 1], stress=f[:, :, 2:6],
                       bond_damage=b[:, 0], bond_eps_p_max=b[:, 1], bond_d_max=b[:, 2])


def checkpoint_to_resume(work: Path, sha: str) -> int | None:
    """The checkpoint a resumed loading starts from: the last complete one, if written by
    the program whose sha256 is ``sha`` (another program's would not give the same run)."""
    stamp = work / "ckpt" / "program.sha256"
    if not stamp.is_file() or stamp.read_text().strip() != sha:
        return None
    return latest_checkpoint(work)


def states_kept_on_resume(cfg: RunConfig, run_dir: str | Path) -> list[str]:
    """The stored states a resumed ``load_stage(cfg, run_dir, resume=True)`` keeps.

    Those of the load steps up to the checkpoint it resumes from (the later ones are
    written again), complete on disk; none when it would start over.
    """
    run_dir = Path(run_dir)
    work = run_dir / "loading"
    if not (run_dir / "mesh" / "loading.msh").is_file() or not (work / "ckpt").is_dir():
        return []
    _, sha = render_program(cfg, run_dir)
    start = checkpoint_to_resume(work, sha)
    if start is None:
        return []
    return [name for step, name, _ in state_steps(cfg) + bottom_states(cfg) if step <= start
            and (work / "states" / name / "fields.txt").is_file()
            and (work / "states" / name / "mesh.msh").is_file()]


def checkpoint_counts(work: Path, step: int) -> dict[str, int]:
    """The counts a checkpoint carries (``edp/loading_io.idp``, ``WriteCheckpoint``): those
    of the run up to its step, named as :func:`program_counts` names them.

    A program stopped from outside prints no counts; the ones of the checkpoint a resume
    goes on from are what its run has done for good.
    """
    header = (work / "ckpt" / f"step_{step}" / "state.txt").open().readline().split()
    # step lcur wallMoved nRemesh sinceRemesh haveDu duScale nFactor nEroded erodedArea
    return {"program_remeshes": int(header[3]), "program_factorisations": int(header[7]),
            "program_eroded": int(header[8])}


def latest_checkpoint(work: Path) -> int | None:
    """The last complete checkpoint step in ``work/ckpt`` (its state ends with END)."""
    best = None
    for d in (work / "ckpt").glob("step_*"):
        st = d / "state.txt"
        if not (st.is_file() and (d / "mesh.msh").is_file()):
            continue
        with open(st, "rb") as fh:
            fh.seek(max(0, st.stat().st_size - 8))
            if b"END" not in fh.read():
                continue
        try:
            step = int(d.name.split("_", 1)[1])
        except ValueError:
            continue
        best = step if best is None else max(best, step)
    return best


# ----------------------------------------------------------------------------- results


def first_strain(strain: np.ndarray, count: np.ndarray) -> float:
    """The strain of the first step where ``count`` > 0 (NaN if never)."""
    idx = np.nonzero(count > 0)[0]
    return float(strain[idx[0]]) if len(idx) else float("nan")


def initial_modulus(strain: np.ndarray, stress: np.ndarray, n_plastic: np.ndarray,
                    max_points: int = 10) -> float:
    """M0 in MPa: least-squares slope through the origin of the elastic start of the curve.

    Uses the steps before the first plastic bond (at most ``max_points``, at least 2).
    """
    elastic = np.nonzero(n_plastic <= 0)[0]
    n = int(min(max_points, max(len(elastic), 2), len(strain)))
    e, s = strain[:n], stress[:n]
    return float(np.dot(e, s) / np.dot(e, e))


def write_vtu(path: Path, st: StateFields) -> Path:
    """A binary ParaView ``.vtu`` of a state (meshio): triangles with the damage, plastic
    strain, stress components, mean and von Mises stress as cell values and as vertex
    values (:func:`cemgran.export.state_fields`)."""
    from .vtu import write_state_vtu

    return write_state_vtu(path, st.vertices, st.triangles, st.region, st.damage, st.eps_p,
                           st.stress)


STOP_STATE_DIR = "stop_state"

CRUSHED_BOND_AREA = 0.9
"""A bond whose meshed area at a state is below this fraction of its packed area is
counted as crushed (``loading.h5`` ``states/*`` attribute ``crushed_bonds``, the report).
The plastic flow keeps the volume, so a bond loses area only by elastic compression, and
a tenth of it needs a mean stress of about a tenth of the cement's bulk modulus (3.4 GPa,
so 360 MPa, 2.7 times its yield limit): a bond squeezed between two beads that close in
along a chain. An unloaded bond's meshed area is 0.6-1.8 % above its packed one (the
chords of its menisci; `paper` seed 4); `small` loses at most 6 % in any bond by 1.58 %;
on `paper` seed 4, three bonds were below 0.9 when the loading stopped at 1.54 %, the
most crushed at 0.71."""


def bond_area_ratios(st: StateFields, packed_area: np.ndarray) -> np.ndarray:
    """Each bond's meshed area at a stored state over its packed area (``packing.h5``
    ``bonds/area``), one value per bond; NaN for a bond with no packed area."""
    from .meshing import triangle_signed_areas

    n = len(packed_area)
    bond = st.region - BOND_TAG0
    inside = (bond >= 0) & (bond < n)
    area = np.abs(triangle_signed_areas(st.vertices, st.triangles[inside]))
    meshed = np.bincount(bond[inside], weights=area, minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(packed_area > 0, meshed / packed_area, np.nan)


CROSSING_DEPTH_MM = 1e-5
"""Depth past another body's surface from which a free-surface vertex of a stored state
counts as crossing that body, mm (10 nm: far above the round-off of the states'
coordinates). The body contact keeps surfaces 1 µm apart and its penalty closes that by
0.05 µm under 100 MPa, so a vertex inside another body is one the contact did not hold;
the mesher and bamg then refuse that state's mesh ("the boundary is crossing")."""


FOLDED_JUNCTION_DEG = 90.0
"""Void angle at a bead/bond junction below which a stored state counts the junction as
folded, degrees. The packed menisci leave their beads with voids of 144–147° (at the
default ``packing.bond_contact_angle`` of 30°; 134–138° at 40°); under 90° the bond's
free surface has turned by some 50° or more about the junction, towards its bead, where
the cement squeezed out of the neck spreads along the bead and the body contact starts
to hold the two."""


def junction_void_angles(st: StateFields) -> np.ndarray:
    """The angle of the void at every junction of a bead's interface with its bond's free
    surface (an interface vertex, ``vertex_label`` 5, that the material does not surround),
    degrees: 360° less the angles of the triangles at it. Walls' vertices are left out."""
    xy, tri = st.vertices, st.triangles
    total = np.zeros(len(xy))
    for c in range(3):
        u = xy[tri[:, (c + 1) % 3]] - xy[tri[:, c]]
        v = xy[tri[:, (c + 2) % 3]] - xy[tri[:, c]]
        # the angle at corner c, from its cross and dot products (no arccos rounding)
        np.add.at(total, tri[:, c], np.abs(np.arctan2(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0],
                                                      (u * v).sum(axis=1))))
    void = 360.0 - np.degrees(total[st.vertex_label == 5])
    return void[void > 1e-6]           # an inner interface vertex: 360° to round-off


@dataclass(frozen=True)
class Crossing:
    """A free-surface vertex of a stored state inside another body.

    Attributes
    ----------
    region, other : int
        The vertex's region (body) and the one it lies in (beads 1–N, bond j
        ``BOND_TAG0 + j``).
    x, y : float
        The vertex, mm.
    depth : float
        Its distance to the nearest edge of the triangle it lies in, mm.
    """

    region: int
    other: int
    x: float
    y: float
    depth: float


def body_crossings(st: StateFields, min_depth: float = CROSSING_DEPTH_MM) -> list[Crossing]:
    """The free-surface vertices (``vertex_label`` 6) of a state that lie inside a
    triangle of another region, deeper than ``min_depth`` (mm), deepest first: one per
    vertex, in the triangle it lies deepest in."""
    from scipy.spatial import cKDTree

    tri, xy = st.triangles, st.vertices
    owner = np.full(len(xy), -1, dtype=np.int64)
    for c in range(3):
        owner[tri[:, c]] = st.region
    surface = np.flatnonzero(st.vertex_label == 6)
    if len(surface) == 0 or len(tri) == 0:
        return []
    corners = xy[tri]                                       # (nt, 3, 2)
    centre = corners.mean(axis=1)
    reach = np.linalg.norm(corners - centre[:, None, :], axis=2).max(axis=1)
    near = cKDTree(centre).query_ball_point(xy[surface], r=float(reach.max()))
    v = np.repeat(surface, [len(n) for n in near])
    k = np.fromiter((j for n in near for j in n), dtype=np.int64, count=len(v))
    keep = ((st.region[k] != owner[v]) & np.all(tri[k] != v[:, None], axis=1)
            & (np.linalg.norm(xy[v] - centre[k], axis=1) <= reach[k]))
    v, k = v[keep], k[keep]
    # barycentric coordinates of v in triangle k; the distance to the edge opposite corner
    # i is lambda_i times the height on that edge, 2A / |edge|
    def twice_area(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (r[:, 0] - p[:, 0]) * (q[:, 1] - p[:, 1])

    a, b, c = corners[k, 0], corners[k, 1], corners[k, 2]
    area2 = twice_area(a, b, c)
    q = xy[v]
    lam = np.stack([twice_area(q, b, c), twice_area(a, q, c), twice_area(a, b, q)],
                   axis=1) / area2[:, None]
    edge = np.stack([np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1),
                     np.linalg.norm(b - a, axis=1)], axis=1)
    depth = (lam * np.abs(area2)[:, None] / edge).min(axis=1)
    hit = depth > min_depth
    best: dict[int, tuple[float, int]] = {}
    for vi, ki, d in zip(v[hit], k[hit], depth[hit]):
        if d > best.get(vi, (0.0, -1))[0]:
            best[vi] = (float(d), int(ki))
    found = [Crossing(int(owner[vi]), int(st.region[ki]), float(xy[vi, 0]), float(xy[vi, 1]),
                      d) for vi, (d, ki) in best.items()]
    return sorted(found, key=lambda c: -c.depth)


def adopt_stop_state(cfg: RunConfig, work: Path) -> str | None:
    """Make the state a stopped loading program wrote (``DIR/loading/stop_state``) one of
    its states, ``states/e<strain>-stop``, so that it is probed and measured like the
    others (its exact strain is in its ``fields.txt``).

    Returns its name; None (and the directory removed) when there is none, when it is
    incomplete, or when it is a stored configured state over again (a stop before any
    increment of the step after that state's).
    """
    src = work / STOP_STATE_DIR
    fields = src / "fields.txt"
    try:
        strain = read_state_fields(fields).strain if fields.is_file() else None
    except (ValueError, IndexError):
        strain = None
    if strain is not None and strain > 0:
        for _, name, _ in state_steps(cfg):
            done = work / "states" / name / "fields.txt"
            if done.is_file() and math.isclose(state_file_strain(done) or -1.0, strain,
                                                rel_tol=1e-9):
                strain = None      # that state, already stored
                break
    if strain is None or strain <= 0:
        shutil.rmtree(src, ignore_errors=True)
        return None
    name = f"{state_name(strain)}-stop"
    dest = work / "states" / name
    shutil.rmtree(dest, ignore_errors=True)
    dest.parent.mkdir(parents=True, exist_ok=True)
    src.rename(dest)
    return name


def state_file_strain(fields: str | Path) -> float | None:
    """The strain on the first line of a state's ``fields.txt`` (None if it names none),
    without parsing the rest."""
    with open(fields) as fh:
        head = fh.readline().split()
    return float(head[1]) if len(head) >= 2 and head[0] == "strain" else None


def remove_stop_states(cfg: RunConfig, work: Path) -> list[str]:
    """Remove the states an earlier stopped attempt adopted (every stored state that is not
    a configured one), their probes (``DIR/probes/<state>-*``) and its ``stop_state``: a
    resumed loading goes past them. Returns their names."""
    shutil.rmtree(work / STOP_STATE_DIR, ignore_errors=True)
    configured = {n for _, n, _ in state_steps(cfg) + bottom_states(cfg)} | {"initial"}
    removed = []
    root = work / "states"
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        if p.is_dir() and p.name not in configured:
            shutil.rmtree(p)
            for probe in (work.parent / "probes").glob(f"{p.name}-*"):
                shutil.rmtree(probe, ignore_errors=True)
            removed.append(p.name)
    return removed


REMESH_FIELDS = ("step", "d_int_before", "d_int_transferred", "d_int_balanced", "residual",
                 "balanced", "undone", "ndof", "pieces")


def read_remesh_records(log: Path, last_step: int) -> list[dict[str, float]]:
    """The program's ``REMESH`` records (one per re-mesh) up to ``last_step``.

    The log is appended to by every attempt of a resumed loading: a record of a step at or
    before the previous record's step starts another attempt, which replaces what the
    earlier one said from that step on. Several re-meshes of one step are all kept.
    """
    rows: list[dict[str, float]] = []
    if not log.is_file():
        return rows
    for line in log.read_text(errors="replace").splitlines():
        if not line.startswith("REMESH "):
            continue
        rec = dict(kv.split("=", 1) for kv in line.split()[1:] if "=" in kv)
        rec.setdefault("undone", "0")      # logs of programs that never undid a re-mesh
        rec.setdefault("pieces", "1")      # ... or balanced in one piece
        try:
            row = {k: float(rec[k]) for k in REMESH_FIELDS}
        except (KeyError, ValueError):
            continue            # a line cut by a kill
        if rows and row["step"] < rows[-1]["step"]:
            rows = [r for r in rows if r["step"] < row["step"]]
        rows.append(row)
    return [r for r in rows if r["step"] <= last_step]


# The pairs of bodies that came into contact, one line each (edp/contact.idp,
# ContactRecordBodies).
CONTACT_BODIES_FILE = "contact_bodies.txt"


def read_contact_bodies(path: Path, last_step: int) -> np.ndarray:
    """The distinct pairs of bodies that came into contact, up to ``last_step``.

    Each line of ``path`` is ``step tagA tagB`` (region tags, tagA < tagB: beads from 1,
    bonds from 100001), written by the program the first time in its run that a node of
    one body carries a contact force on the other's surface at the end of an accepted
    increment. A resumed run writes again the pairs it meets anew: each pair is kept once,
    at its first step. A line cut by a kill is skipped.

    Parameters
    ----------
    path : Path
        ``DIR/loading/contact_bodies.txt`` (missing: no contact, or no body contact).
    last_step : int
        The last step of the curve; later lines (of an attempt that went further before a
        resume) are left out.

    Returns
    -------
    ndarray
        ``(n, 3)`` int64 rows ``(first_step, tagA, tagB)``, by first step then tags.
    """
    first: dict[tuple[int, int], int] = {}
    if path.is_file():
        for line in path.read_text(errors="replace").splitlines():
            parts = line.split()
            if len(parts) != 3 or not all(p.lstrip("-").isdigit() for p in parts):
                continue
            step, a, b = (int(p) for p in parts)
            if step <= last_step:
                key = (min(a, b), max(a, b))
                first[key] = min(step, first.get(key, step))
    rows = sorted((step, a, b) for (a, b), step in first.items())
    return np.array(rows, dtype=np.int64).reshape(-1, 3)


def own_bead_contacts(bodies: np.ndarray, bond_pairs: np.ndarray, bond_tag0: int) -> int:
    """How many pairs of bodies in contact are a bond and one of its own two beads.

    Such a contact is the bond's free surface folded onto its bead next to their
    interface (cement squeezed out of the neck); a bond against a third bead, or two
    beads, is a contact through the packing.

    Parameters
    ----------
    bodies : ndarray (n, 2) or (n, 3)
        Region tags of the pairs (the last two columns; :func:`read_contact_bodies`'s rows
        or ``contact/bodies``): beads from 1, bonds from ``bond_tag0``.
    bond_pairs : ndarray (M, 2)
        The 0-based bead indices each bond joins (``packing.h5`` ``bonds/pair``).
    bond_tag0 : int
        Region tag of the first bond.
    """
    tags = np.asarray(bodies, dtype=np.int64)[:, -2:]
    lo, hi = tags.min(axis=1), tags.max(axis=1)
    bond = hi - bond_tag0
    # one bead and one bond, the bond known to the packing
    mixed = (lo < bond_tag0) & (hi >= bond_tag0) & (bond < len(bond_pairs))
    bead = lo[mixed] - 1
    ends = np.asarray(bond_pairs, dtype=np.int64)[bond[mixed]]
    return int(((ends[:, 0] == bead) | (ends[:, 1] == bead)).sum())


def truncate_contact_bodies(path: Path, last_step: int) -> None:
    """Keep the lines of ``path`` of steps <= ``last_step`` (before a resume from that
    step's checkpoint: the resumed run writes the pairs of the later steps again)."""
    if not path.is_file():
        return
    keep = [ln for ln in path.read_text(errors="replace").splitlines()
            if len(ln.split()) == 3 and ln.split()[0].isdigit()
            and int(ln.split()[0]) <= last_step]
    atomic_write_text(path, "".join(ln + "\n" for ln in keep))


def write_curve_branches(g, cfg: RunConfig, curve: dict[str, np.ndarray]) -> None:
    """``curve/branch`` and ``curve/cycle`` beside the other rows (the initial state first):
    each row's branch code (``BRANCHES``: 0 loading, 1 unloading, 2 reloading) and its cycle
    (−1 off the cycles; a cycle's own start row, its state before unloading, counts as
    that cycle's), so that a reader keeps ``branch == 0`` for the monotonic curve."""
    _, cycle = step_branches(cfg)
    steps = curve["step"].astype(np.int64)
    inside = steps < len(cycle)
    g["branch"] = np.concatenate([[BRANCH_LOADING], curve[CURVE_BRANCH]]).astype(np.int64)
    g["branch"].attrs["long_name"] = "0 loading, 1 unloading, 2 reloading"
    g["cycle"] = np.concatenate([[-1], np.where(inside, cycle[np.minimum(steps, len(cycle) - 1)],
                                                -1)]).astype(np.int64)
    g["cycle"].attrs["long_name"] = "index in loading.cycles of the row's cycle (-1: none)"
    g["cycle"].attrs["cycle_strains"] = np.asarray(cfg.loading.cycles, dtype=float)
    for key in ("branch", "cycle"):
        attach_axes(g[key], g["strain"])


def write_loading_h5(cfg: RunConfig, run_dir: Path, program_hash: str,
                     extra_attrs: dict | None = None, stop_state: str | None = None) -> Path:
    """Parse ``DIR/loading`` (curve, states) and write ``DIR/loading.h5`` atomically.

    ``stop_state``: the name of the state a stopped loading was adopted as
    (:func:`adopt_stop_state`), stored beside the configured ones at its own strain with
    ``stop = 1``.
    """
    work = run_dir / "loading"
    curve = read_curve(work / "curve.txt")
    if len(curve["step"]) == 0:
        raise RuntimeError(f"{work / 'curve.txt'} holds no load step")
    strain = np.concatenate([[0.0], curve["strain"]])

    def col(name, first=0.0):
        return np.concatenate([[first], curve[name]])

    area0 = cfg.cell.width * cfg.cell.height
    packed_bond_area = bond_pairs = None
    if (run_dir / "packing.h5").is_file():
        import h5py

        with h5py.File(run_dir / "packing.h5", "r") as pk:
            if "bonds/area" in pk:
                packed_bond_area = pk["bonds/area"][...]
            if "bonds/pair" in pk:
                bond_pairs = pk["bonds/pair"][...]
    bead0 = curve["bead_area"][0] if len(curve["bead_area"]) else 0.0
    pf0 = bead0 / area0 if cfg.packing.kind != "block" else 0.0
    stress = col("stress")
    n_pl = col("n_plastic_bonds")
    n_dm = col("n_damaged_bonds")
    m0 = initial_modulus(strain[1:], stress[1:], n_pl[1:])
    path = run_dir / "loading.h5"
    attrs = provenance(cfg, program_hash, **(extra_attrs or {}))
    series: list[tuple[float, Path]] = []
    with atomic_h5(path, attrs) as f:
        for key, value in (extra_attrs or {}).items():
            f.attrs[key] = value  # numbers stay numbers
        f.attrs["stress_sign"] = STRESS_SIGN
        f.attrs["M0_GPa"] = m0 / 1e3
        f.attrs["strain_first_plastic"] = first_strain(strain, n_pl)
        f.attrs["strain_first_damage"] = first_strain(strain, n_dm)
        f.attrs["axis"] = cfg.loading.axis
        f.attrs["von_mises"] = cfg.loading.von_mises
        f.attrs["n_remeshes"] = int(curve["remeshed"].sum())
        g = f.create_group("curve")
        g["strain"] = strain
        set_units(g["strain"], "1", long_name="macroscopic strain Δl/l0 (fraction, "
                  "compression > 0)")
        # The program gives σ_macro = F/L (compression positive): stored tension positive.
        g["stress"] = -stress
        set_units(g["stress"], "MPa", long_name="macroscopic stress on the moving wall, "
                  "-F/L (tension positive: the paper's sigma_macro is -stress)")
        g["d_ave"] = col("d_ave")
        set_units(g["d_ave"], "1", long_name="average damage of the bonds (fraction)")
        g["packing_fraction"] = col("packing_fraction", pf0)
        set_units(g["packing_fraction"], "1")
        g["n_plastic_bonds"] = n_pl.astype(np.int64)
        g["n_damaged_bonds"] = n_dm.astype(np.int64)
        g["area"] = col("area", area0)
        set_units(g["area"], "mm2", long_name="area of the sample")
        for key in ("stress", "d_ave", "packing_fraction", "n_plastic_bonds",
                    "n_damaged_bonds", "area"):
            attach_axes(g[key], g["strain"])
        write_curve_branches(g, cfg, curve)
        # Per load step (no row for the initial state): against the step number.
        g["step"] = curve["step"].astype(np.int64)
        for extra in ("nt", "ndof", "iterations", "residual", "remeshed", "contact_length",
                      "d_int_remesh_change", "ep_max", "substeps", "wall_time",
                      "body_contacts", "eroded_area"):
            g[extra] = curve[extra]
            attach_axes(g[extra], g["step"])
        for key, units in (("contact_length", "mm"), ("d_int_remesh_change", "mm2"),
                           ("residual", "1"),
                           ("ep_max", "1"), ("wall_time", "s"), ("eroded_area", "mm2")):
            set_units(g[key], units)
        remesh = read_remesh_records(work / "freefem.log", int(curve["step"][-1]))
        rg = f.create_group("remesh")
        rg.attrs["description"] = ("one row per re-mesh: the damage integral before it, after "
                                   "the transfer and after the balancing solve, that "
                                   "solve's relative residual, whether it balanced, and "
                                   "whether the re-mesh was undone for want of balance "
                                   "(the run then went on from the previous mesh); ndof: "
                                   "the new mesh's; pieces: the converged fractions the "
                                   "balance released the transfer's defect in")
        for key in REMESH_FIELDS:
            rg[key] = np.array([r[key] for r in remesh], dtype=float)
        for key in ("d_int_before", "d_int_transferred", "d_int_balanced"):
            set_units(rg[key], "mm2")
        set_units(rg["residual"], "1")
        bodies = read_contact_bodies(work / CONTACT_BODIES_FILE, int(curve["step"][-1]))
        cg = f.create_group("contact")
        cg.attrs["description"] = ("one row per pair of bodies (region tags) that came into "
                                   "contact: a node of one carrying a contact force on the "
                                   "other's surface at the end of an accepted increment, "
                                   "from its first step")
        cg["first_step"] = bodies[:, 0]
        cg["bodies"] = bodies[:, 1:]
        bond_tag0 = int(_labels(run_dir).get("bond_tag0", BOND_TAG0))
        f.attrs["contact_body_pairs"] = len(bodies)
        f.attrs["contact_bead_pairs"] = int((bodies[:, 1:] < bond_tag0).all(axis=1).sum())
        if bond_pairs is not None:
            f.attrs["contact_own_bead_pairs"] = own_bead_contacts(bodies, bond_pairs, bond_tag0)
        sg = f.create_group("states")
        stored = [(step, name, s, False) for step, name, s in state_steps(cfg)]
        # A cycle's bottom is stored at the strain it reached (from its fields.txt).
        stored += [(step, name, None, False) for step, name, _ in bottom_states(cfg)]
        if stop_state is not None:
            stored.append((int(curve["step"][-1]), stop_state, None, True))
        for step, name, s, stop in stored:
            fields = work / "states" / name / "fields.txt"
            if not fields.is_file():
                continue
            st = read_state_fields(fields)
            h = sg.create_group(name)
            h.attrs["strain"] = st.strain if stop or s is None else s
            h.attrs["step"] = step
            branch, cycle = step_branches(cfg)
            if step < len(branch):
                h.attrs["branch"] = BRANCHES[branch[step]]
                h.attrs["cycle"] = int(cycle[step])
            h.attrs["stop"] = int(stop)
            h.attrs["step_strain"] = st.strain
            h.attrs["width_mm"] = float(np.ptp(st.vertices[:, 0]))
            h.attrs["height_mm"] = float(np.ptp(st.vertices[:, 1]))
            h.attrs["p1dc_layout"] = ("(nt, 3): dof j of triangle k sits 1% inside "
                                      "towards vertex j from the centroid")
            h["vertices"] = st.vertices
            set_units(h["vertices"], "mm")
            h["vertex_label"] = st.vertex_label
            h["vertex_label"].attrs["description"] = (
                "smallest label of the boundary edges the vertex ends (walls bottom 1, "
                "right 2, top 3, left 4; bead/bond interface 5; free surface 6), 0 inside")
            h["triangles"] = st.triangles
            h["region"] = st.region
            h["damage"] = st.damage
            set_units(h["damage"], "1")
            h["eps_p"] = st.eps_p
            set_units(h["eps_p"], "1", long_name="equivalent plastic strain")
            h["stress"] = st.stress
            set_units(h["stress"], "MPa", components="sxx, syy, sxy, szz (tension positive)")
            h["bond_damage"] = st.bond_damage
            set_units(h["bond_damage"], "mm2", long_name="integral of d over each bond")
            h["bond_eps_p_max"] = st.bond_eps_p_max
            set_units(h["bond_eps_p_max"], "1")
            if packed_bond_area is not None and len(packed_bond_area):
                ratio = bond_area_ratios(st, packed_bond_area)
                h["bond_area_ratio"] = ratio
                set_units(h["bond_area_ratio"], "1",
                          long_name="meshed area of each bond over its packed area")
                h.attrs["crushed_bonds"] = int(np.sum(ratio < CRUSHED_BOND_AREA))
            voids = junction_void_angles(st)
            h.attrs["junctions_folded"] = int(np.sum(voids < FOLDED_JUNCTION_DEG))
            h.attrs["junction_void_min_deg"] = float(voids.min()) if len(voids) else np.nan
            crossings = body_crossings(st)
            h.attrs["crossing_vertices"] = len(crossings)
            if crossings:
                deepest = crossings[0]
                h.attrs["crossing_regions"] = [deepest.region, deepest.other]
                h.attrs["crossing_at_mm"] = [deepest.x, deepest.y]
                h.attrs["crossing_depth_mm"] = deepest.depth
            vtu = write_vtu(work / "states" / name / "state.vtu", st)
            # Relative to the run directory: the attribute survives a copy of the run.
            h.attrs["vtu"] = vtu.relative_to(run_dir).as_posix()
            series.append((float(h.attrs["strain"]), vtu))
    if series:
        from .vtu import write_loading_series

        write_loading_series(work / "states.pvd", series)
    return path


# ----------------------------------------------------------------------------- stage


class LoadingIncomplete(RuntimeError):
    """The loading stopped before its final strain; ``loading.h5`` holds what it reached.

    Attributes
    ----------
    path : Path
        The ``loading.h5`` written from the steps and states reached.
    strain : float
        Last converged macroscopic strain.
    final_strain : float
        The strain the configuration asked for.
    reason : str
        The program's own ``ERROR`` line (step, strain, residual), or what stopped it.
    resumable : bool
        The program was stopped from outside (its memory limit, a kill): a resumed run
        goes on from its last checkpoint instead of taking the stop as the result.
    """

    def __init__(self, path: Path, strain: float, final_strain: float, reason: str,
                 resumable: bool = False):
        self.path, self.strain, self.final_strain, self.reason = path, strain, final_strain, reason
        self.resumable = resumable
        super().__init__(f"loading stopped at strain {100 * strain:.3f} % of "
                         f"{100 * final_strain:.3f} %: {reason}; {path} holds the curve and "
                         f"the states reached")


def explain_stop(reason: str, packing_file: str | Path | None,
                 state_file: str | Path | None = None) -> str:
    """The program's ``ERROR`` line, with what its ``region=`` tag is and how it looks.

    The loading program ends a stop with ``region=R at=(x,y)``: for a distorted mesh the
    triangle the move inverts, for an increment that does not converge the node where the
    last iterate's residual is largest. This adds what ``R`` is in the packing (a bond,
    its two beads and its initial gap, or a bead) so a user can find it on the figures,
    and, from the state the program stopped in, how far that bond has gone: the share of
    its packed area its cement still covers (the plastic flow keeps the volume, so what
    is lost is elastic compression: a crushed bond), and its largest accumulated plastic
    strain and damage.

    Parameters
    ----------
    reason : str
        The ``ERROR`` line.
    packing_file : path-like or None
        The run's ``packing.h5``; without it the line is returned as it is.
    state_file : path-like or None
        The ``fields.txt`` of the state the program stopped in; without it (or when it
        cannot be read) the bond's state is left out.

    Returns
    -------
    str
    """
    m = re.search(r"region=(\d+)", reason)
    if m is None or packing_file is None or not Path(packing_file).is_file():
        return reason
    tag = int(m.group(1))
    import h5py

    from .meshing import region_name

    with h5py.File(packing_file, "r") as f:
        if tag >= BOND_TAG0 and "bonds/pair" in f:
            j = tag - BOND_TAG0
            if j >= len(f["bonds/pair"]):
                return reason
            a, b = (int(i) for i in f["bonds/pair"][j])
            gap = float(f["bonds/length"][j])
            packed_area = f["bonds/area"][...] if "bonds/area" in f else None
            what = f"bond {j}, between beads {a} and {b}, initial gap {1e3 * gap:.1f} µm"
            state = _bond_at_stop(state_file, j, packed_area)
            if state:
                what += f"; at the stop {state}"
        elif 1 <= tag <= len(f["beads/radius"]):
            what = region_name(tag)
        else:
            return reason
    where = ("the triangle the move inverts is in" if "distorted mesh" in reason
             else "the residual is largest in")
    return f"{reason} [{where} {what}]"


def _bond_at_stop(state_file, j: int, packed_area: np.ndarray | None) -> str:
    """How bond ``j`` looks in the stored state ``state_file``: its meshed area against
    its packed area (``packed_area``, every bond's), its largest εp and d; "" when
    unknown."""
    if state_file is None or not Path(state_file).is_file():
        return ""
    try:
        st = read_state_fields(state_file)
    except (ValueError, IndexError, OSError):
        return ""
    if j >= len(st.bond_eps_p_max):
        return ""
    parts = []
    if packed_area is not None and j < len(packed_area) and packed_area[j] > 0:
        ratio = bond_area_ratios(st, packed_area)[j]
        parts.append(f"its cement covers {100 * ratio:.0f} % of its packed area")
    parts.append(f"εp reaches {st.bond_eps_p_max[j]:.3g} and d {st.bond_d_max[j]:.2f}")
    return ", ".join(parts)


# The program's exit code when a step does not converge after its cuts (or the mesh stays
# distorted): what it reached is kept, the run is not lost.
EXIT_NO_CONVERGENCE = 4
# Ends that come from outside the program, with what they were: the states reached are
# kept as for a stop, and a resumed run goes on from the last checkpoint, since the same
# program given more memory (or left alone) would go further.
RESUMABLE_EXITS = {EXIT_MEMORY_LIMIT: "stopped at its memory limit (loading.memory_share)",
                   -9: "killed (signal 9: the kernel's out-of-memory killer, or a kill -9)"}


def check_loading_memory(cfg: RunConfig, run_dir: str | Path) -> float:
    """Refuse a loading whose mesh needs more memory than its limit, before it starts.

    The configuration's check (:func:`cemgran.config.estimated_sizes`) estimates the mesh;
    this one counts the P2 dofs of the mesh the stage will load (``mesh/report.json``), at
    :data:`cemgran.config.LOADING_BYTES_PER_DOF`. A loading that cannot fit would otherwise
    run for hours and stop at its limit.

    Returns
    -------
    float
        The estimated resident memory of the loading program, MiB.

    Raises
    ------
    ConfigError
        On ``loading.memory_share``, with the mesh's dofs, the estimate and the limit.
    """
    report_path = Path(run_dir) / "mesh" / "report.json"
    if not report_path.is_file():        # a mesh made outside the mesh stage: not counted
        return 0.0
    dofs = 2 * json.loads(report_path.read_text())["loading"]["p2_nodes"]
    need = LOADING_BYTES_PER_DOF * dofs
    share = cfg.loading.memory_share
    limit = share * machine_memory_bytes()
    if need > limit:
        raise ConfigError("loading.memory_share", share,
                          f"a limit above what the loading mesh needs: mesh/loading.msh has "
                          f"{dofs / 1e6:.3g} M P2 dofs, about {need / 2**30:.3g} GiB at "
                          f"{LOADING_BYTES_PER_DOF:.0f} B a dof, more than {share:.0%} of this "
                          f"machine's {machine_memory_bytes() / 2**30:.3g} GiB "
                          f"({limit / 2**30:.3g} GiB); a larger loading.memory_share, or a "
                          "coarser mesh (mesh.h_fine, mesh.bond_elements_across)")
    return need / 2**20


def load_stage(cfg: RunConfig, out_dir: str | Path, resume: bool = False,
               progress: Callable[[dict], None] | None = None, tangent: str = "consistent",
               echo: Callable[[str], None] | None = None, **options) -> Path:
    """Run the quasi-static loading of ``DIR`` and write ``DIR/loading.h5``.

    Parameters
    ----------
    cfg : RunConfig
        The run configuration (sections cell, beads, bonds, mesh, loading).
    out_dir : path-like
        The run directory; it must hold ``mesh/loading.msh`` (``cemgran mesh``).
    resume : bool
        Continue from the last complete checkpoint of ``DIR/loading/ckpt`` (if the
        program is unchanged), else start over.
    progress : callable, optional
        Called with the fields of every ``PROGRESS`` line (one per load step).
    tangent : str
        ``"consistent"`` or ``"elastic"`` (see :class:`SolverSettings`).
    echo : callable, optional
        Receives FreeFEM's other output lines.
    **options
        More :class:`SolverSettings` fields.

    Returns
    -------
    Path
        ``DIR/loading.h5``.
    """
    from .freefem import run

    validate(cfg)
    run_dir = Path(out_dir)
    require_file(run_dir / "mesh" / "loading.msh", "cemgran mesh")
    check_loading_memory(cfg, run_dir)
    work = run_dir / "loading"
    program, sha = render_program(cfg, run_dir, tangent=tangent, **options)
    stamp = work / "ckpt" / "program.sha256"
    start = checkpoint_to_resume(work, sha) if resume else None
    stamped = stamp.read_text().strip() if resume and stamp.is_file() else None
    if stamped is not None and stamped != sha and latest_checkpoint(work) is not None:
        # A checkpoint of another program (a changed config or cemgran) would not give
        # the uninterrupted run's result: say so, since the run starts over.
        LOGGER.warning(f"load: the loading program changed since {work / 'ckpt'} was "
                       f"written (sha {stamped[:12]} → {sha[:12]}); its checkpoints are "
                       "discarded and the loading starts over")
    if start is None:
        remove_stop_states(cfg, work)       # with their probes, and stop_state
        for sub in ("ckpt", "states"):
            shutil.rmtree(work / sub, ignore_errors=True)
            (work / sub).mkdir(parents=True)
        (work / "curve.txt").unlink(missing_ok=True)
        (work / CONTACT_BODIES_FILE).unlink(missing_ok=True)
        atomic_write_text(stamp, sha + "\n")
        args: tuple[str, ...] = ()
    else:
        truncate_curve(work / "curve.txt", start)
        truncate_contact_bodies(work / CONTACT_BODIES_FILE, start)
        remove_stop_states(cfg, work)
        args = ("-restart", str(start))
    t0 = time.monotonic()
    from .freefem import FreeFemError

    run_stats: dict = {}
    memory_limit_mib = cfg.loading.memory_share * machine_memory_bytes() / 2**20
    try:
        output = run(program, args=args, timeout=cfg.loading.timeout_s, progress=progress,
                     log=work / "freefem.log", echo=echo, env={"OMP_NUM_THREADS": "1"},
                     silence_timeout=cfg.loading.silence_timeout_s, stats=run_stats,
                     memory_limit_mib=memory_limit_mib)
    except FreeFemError as exc:
        curve = work / "curve.txt"
        resumable = exc.returncode in RESUMABLE_EXITS
        if (exc.returncode != EXIT_NO_CONVERGENCE and not resumable) or not curve.is_file() \
                or len(read_curve(curve)["step"]) == 0:
            raise
        if resumable:
            # Stopped from outside: no stop state, the states and checkpoints reached stay.
            last = latest_checkpoint(work)
            counts = checkpoint_counts(work, last) if last else {}
            said = f": {exc.message}" if exc.returncode == EXIT_MEMORY_LIMIT else ""
            reason = (f"the loading program was {RESUMABLE_EXITS[exc.returncode]}{said}; "
                      "a resumed run (--resume) goes on from "
                      + (f"the checkpoint of step {last}" if last else "the start"))
            stop_state = None
        else:
            reason = next((ln.strip() for ln in reversed(exc.tail.splitlines())
                           if ln.startswith("ERROR")), exc.message)
            reason = explain_stop(reason, run_dir / "packing.h5",
                                  work / STOP_STATE_DIR / "fields.txt")
            stop_state = adopt_stop_state(cfg, work)
            counts = program_counts(exc.tail, "COUNTS")
        reached = float(read_curve(curve)["strain"][-1])
        path = write_loading_h5(cfg, run_dir, sha, {
            **counts,
            "resumed_from_step": start if start else 0, "completed": 0,
            "stopped_at_strain": reached, "stop_reason": reason,
            "stop_state": stop_state or "", "resumable": int(resumable),
            "freefem_seconds": round(time.monotonic() - t0, 2),
            "freefem_longest_silence_s": run_stats["longest_silence_s"],
            "freefem_peak_resident_mib": run_stats.get("peak_resident_mib", 0.0)},
            stop_state=stop_state)
        raise LoadingIncomplete(path, reached, cfg.loading.final_strain, reason,
                                resumable=resumable) from None
    if "DONE steps=" not in output:
        # MUMPS aborts through MPI_ABORT with exit status 0: never trust a silent end.
        from .freefem import FreeFemError, parse_error

        line, msg = parse_error(output)
        raise FreeFemError(program, -1, line, msg, "\n".join(output.splitlines()[-40:]))
    elapsed = time.monotonic() - t0
    return write_loading_h5(cfg, run_dir, sha, {"resumed_from_step": start if start else 0,
                                                "completed": 1,
                                                "freefem_seconds": round(elapsed, 2),
                                                "freefem_longest_silence_s":
                                                    run_stats["longest_silence_s"],
                                                "freefem_peak_resident_mib":
                                                    run_stats["peak_resident_mib"],
                                                **program_counts(output, "DONE")})


def program_counts(output: str, tag: str) -> dict[str, int]:
    """The loading program's counts (re-meshes, ALE moves, factorisations, balancing solves
    committed without their move or not converged) from its last ``tag`` line.

    Parameters
    ----------
    output : str
        The program's output (or its tail).
    tag : str
        ``"DONE"`` (the end of a completed run) or ``"COUNTS"`` (printed on a stop).

    Returns
    -------
    dict
        ``{"program_<name>": count}``; empty when there is no such line.
    """
    line = next((ln for ln in reversed(output.splitlines()) if ln.startswith(tag + " ")), "")
    return {f"program_{k}": int(float(v)) for k, v in
            (kv.split("=", 1) for kv in line.split()[1:]) if k != "seconds"}


__all__ = ["LoadingIncomplete", "explain_stop", "oedometer_analytic", "damage_law",
           "yield_radius_factor", "render_program",
           "SolverSettings", "template_context", "load_stage", "read_curve", "read_state_fields",
           "state_file_strain",
           "write_loading_h5", "adopt_stop_state", "remove_stop_states", "program_counts",
           "checkpoint_counts",
           "latest_checkpoint", "state_steps", "BRANCHES", "Cycle", "cycle_schedule",
           "program_step", "program_step_count", "step_branches", "bottom_states",
           "initial_modulus",
           "write_vtu"]

