"""Unload-reload cycles: the step schedule, the unloading modulus of a homogeneous block
against (1 − d)(λ + 2μ), and d_static on the small sample."""

import math
import shutil

import h5py
import numpy as np
import pytest

from cemgran.config import ConfigError, preset, validate, with_value
from cemgran.cycles import (
    cycle_branches,
    cycle_table,
    cycles_markdown,
    initial_log_modulus,
    loading_cycle_table,
    read_cycle_curve,
    static_damage,
    unloading_modulus,
)
from cemgran.loading import (
    BRANCH_LOADING,
    BRANCH_RELOADING,
    BRANCH_UNLOADING,
    cycle_schedule,
    program_step_count,
    read_curve,
    state_steps,
    step_branches,
)

HAVE_FREEFEM = shutil.which("FreeFem++") is not None
needs_freefem = pytest.mark.skipif(not HAVE_FREEFEM, reason="FreeFem++ is not installed")


def with_values(cfg, values):
    for k, v in values.items():
        cfg = with_value(cfg, k, v)
    return validate(cfg)


# ----------------------------------------------------------------------------- settings


def test_no_preset_cycles_unless_asked():
    for name in ("small", "paper", "paper-x", "block"):
        cfg = preset(name)
        assert cfg.loading.cycles == ()
        assert program_step_count(cfg) == cfg.loading.n_steps
        assert cycle_schedule(cfg) == []


@pytest.mark.parametrize("key, value, allowed", [
    ("loading.cycles", (0.02,), "final_strain"),
    ("loading.cycles", (0.0,), "final_strain"),
    ("loading.cycles", (0.008, 0.004), "increasing"),
    ("loading.cycles", (0.004, 0.0041), "one load increment"),
    ("loading.cycle_unload_fraction", 1.0, "0 <= value < 1"),
    ("loading.cycle_unload_fraction", -0.1, "0 <= value < 1"),
    ("loading.cycle_unload_strain", 0.005, "smallest cycle strain"),
    ("loading.cycle_unload_steps", 1, "2 to 100"),
    ("loading.cycle_reload_steps", 0, "1 to 100"),
])
def test_bad_cycle_settings_are_refused_naming_the_key(key, value, allowed):
    cfg = with_value(preset("small"), "loading.cycles", (0.004, 0.008))
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as exc:
        validate(with_value(cfg, key, value))
    assert allowed in str(exc.value)


def test_the_schedule_puts_each_cycle_after_its_load_step():
    cfg = with_values(preset("small"), {"loading.cycles": (0.004, 0.008),
                                        "loading.cycle_unload_steps": 4,
                                        "loading.cycle_reload_steps": 3})
    inc = cfg.loading.final_strain / cfg.loading.n_steps
    c0, c1 = cycle_schedule(cfg)
    assert (c0.load_step, c0.start, c0.bottom, c0.end) == (10, 10, 14, 17)
    assert (c1.load_step, c1.start, c1.bottom, c1.end) == (20, 27, 31, 34)
    assert program_step_count(cfg) == cfg.loading.n_steps + 2 * 7
    branch, cycle = step_branches(cfg)
    assert len(branch) == program_step_count(cfg) + 1
    # between its cycles the program counts load steps as before
    loads = np.nonzero(branch == BRANCH_LOADING)[0]
    assert len(loads) == cfg.loading.n_steps + 1
    np.testing.assert_array_equal(branch[c0.start + 1:c0.bottom + 1], BRANCH_UNLOADING)
    np.testing.assert_array_equal(branch[c0.bottom + 1:c0.end + 1], BRANCH_RELOADING)
    assert set(cycle[c1.start:c1.end + 1]) == {1} and cycle[c1.end + 1] == -1
    # a state at a cycle strain is the one before unloading, the others keep their strain
    steps = {name: step for step, name, _ in state_steps(cfg)}
    assert steps["e0.0040"] == c0.start and steps["e0.0080"] == c1.start
    assert steps["e0.0120"] == round(0.012 / inc) + 14


# ----------------------------------------------------------------------------- numerics


def elastic_branch(m, e0, s0, n):
    """An unloading branch linear in the logarithmic strain: slope m from (e0, s0)."""
    eps = np.linspace(e0, e0 * 0.6, n + 1)[1:]
    return eps, s0 - m * (-np.log1p(-e0) + np.log1p(-eps))


def test_unloading_modulus_is_the_slope_in_log_strain():
    eps, sig = elastic_branch(5000.0, 0.03, 120.0, 6)
    assert unloading_modulus(eps, sig) == pytest.approx(5000.0, rel=1e-12)
    # the engineering-strain slope would be higher by about 1/(1 - eps)
    eng = np.polyfit(np.r_[0.03, eps[:3]], np.r_[120.0, sig[:3]], 1)[0]
    assert eng / 5000.0 - 1 > 0.02
    # only the bottom of the branch counts: a top that falls faster (bonds flowing on after
    # the turn of the load) leaves it alone
    bent = sig - np.array([10.0, 20.0, 30.0, 30.0, 30.0, 30.0])
    assert unloading_modulus(eps, bent) == pytest.approx(5000.0, rel=1e-12)
    assert unloading_modulus(eps, bent, n_fit=6) > 5000.0 * 1.05
    with pytest.raises(ValueError, match="n_fit = 7"):
        unloading_modulus(eps, sig, n_fit=7)


def test_static_damage_and_the_table_join_the_waves_of_the_start_state():
    assert static_damage(9000.0, 10000.0) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="m0 = 0"):
        static_damage(9000.0, 0.0)
    m0 = 10000.0
    strain, stress, branch, cycle, d_ave = [0.0], [0.0], [0], [-1], [0.0]
    for i, (e0, m) in enumerate([(0.004, 9500.0), (0.008, 9000.0)]):
        s0 = m0 * -math.log1p(-e0)
        eps, sig = elastic_branch(m, e0, s0, 4)
        strain += [e0, *eps, *eps[::-1][1:], e0]
        stress += [s0, *sig, *sig[::-1][1:], s0]
        branch += [0] + [1] * 4 + [2] * 4
        cycle += [i] * 9
        d_ave += [0.001 * (i + 1)] * 9
    branches = cycle_branches(strain, stress, branch, cycle, d_ave)
    assert [b.index for b in branches] == [0, 1]
    waves = [{"name": "e0.0080", "strain": 0.008, "d_macro": 0.12}]
    rows = cycle_table(branches, m0, waves)
    assert [r["state"] for r in rows] == ["e0.0040", "e0.0080"]
    np.testing.assert_allclose([r["d_static"] for r in rows], [0.05, 0.1], rtol=1e-9)
    assert [r["d_macro"] for r in rows] == [None, 0.12]
    assert [r["d_ave"] for r in rows] == [0.001, 0.002]
    assert rows[1]["bottom_strain"] == pytest.approx(0.008 * 0.6)
    assert rows[1]["reload_stress_fraction"] == pytest.approx(1.0, rel=1e-12)


def test_initial_log_modulus_takes_the_elastic_loading_rows():
    e = np.linspace(1e-4, 2e-3, 20)
    s = 8000.0 * -np.log1p(-e)
    n_pl = (e > 1e-3).astype(int)
    branch = np.zeros(20, int)
    branch[5:8] = BRANCH_UNLOADING
    s_cyc = s.copy()
    s_cyc[5:8] *= 0.5     # unloading rows: left out
    assert initial_log_modulus(e, s_cyc, n_pl, branch) == pytest.approx(8000.0, rel=1e-12)


# ----------------------------------------------------------------------------- block


def run_block(d, cycles, initial_damage=0.0, **over):
    from cemgran.loading import load_stage
    from cemgran.meshing import mesh_stage

    cfg = with_values(preset("block"), {"loading.cycles": cycles,
                                         "loading.cycle_unload_steps": 4,
                                         "loading.cycle_reload_steps": 2, **over})
    mesh_stage(cfg, d)
    return cfg, load_stage(cfg, d, initial_damage=initial_damage)


@pytest.fixture(scope="module")
def block_monotonic(tmp_path_factory):
    return run_block(tmp_path_factory.mktemp("block_mono"), ())


@needs_freefem
@pytest.mark.freefem
@pytest.mark.parametrize("damage", [0.0, 0.3])
def test_block_unloads_with_the_damaged_p_wave_modulus(tmp_path, damage, block_monotonic):
    """Plane-strain oedometric elastic unloading of a homogeneous block: M_unload =
    (1 − d)(λ + 2μ), from the elastic branch (2 %) and from the plastic plateau (5.5 %,
    yield at 5.0 %, damage from 7.8 %). Measured deviation 4e-6 (the equilibrium tolerance
    of the steps, 1e-6, and the plateau's flow within the first unloading increment); the
    bound 1e-4 is 200 times finer than the bias ε of a slope against the engineering
    strain."""
    b = preset("block").bonds
    cfg, path = run_block(tmp_path, (0.02, 0.055), initial_damage=damage,
                          **{"loading.cycle_bottom_states": True})
    c = read_cycle_curve(path)
    rows = cycle_table(cycle_branches(c["strain"], c["stress"], c["branch"], c["cycle"],
                                      c["d_ave"]), c["M0_MPa"])
    assert [r["strain"] for r in rows] == pytest.approx([0.02, 0.055], abs=1e-12)
    expected = (1 - damage) * (b.lame_lambda + 2 * b.lame_mu)
    for r in rows:
        assert r["M_unload_MPa"] == pytest.approx(expected, rel=1e-4)
        assert r["d_ave"] == pytest.approx(damage, abs=1e-12)
        # the depth was set by the trial increment: the bottom near half the stress
        assert r["bottom_stress_fraction"] == pytest.approx(0.5, abs=0.02)
        # elastic down and up: the reloading ends at the stress the cycle started from
        assert r["reload_stress_fraction"] == pytest.approx(1.0, abs=1e-5)
    with h5py.File(path) as f:
        assert f.attrs["completed"] == 1 and f.attrs["n_remeshes"] == 0
        bottom = f["states/e0.0200-bottom"]
        assert bottom.attrs["branch"] == "unloading" and bottom.attrs["cycle"] == 0
        assert bottom.attrs["strain"] == pytest.approx(rows[0]["bottom_strain"], rel=1e-12)
        assert f["states/e0.0300"].attrs["branch"] == "loading"
        ss = f["states/e0.0300/stress"][:]
    text = read_curve(path.parent / "loading" / "curve.txt")
    assert set(text["branch"]) == {BRANCH_LOADING, BRANCH_UNLOADING, BRANCH_RELOADING}
    if damage == 0:
        # The cycles leave the monotonic loading as it was: the same rows to the bit up to
        # the first cycle; after a cycle the same within the steps' equilibrium tolerance
        # (relative residual 1e-6; measured 7.5e-7 after the elastic cycle, 3.9e-6 after
        # the plastic one), the state at 3 % too.
        _, mono = block_monotonic
        m = read_cycle_curve(mono)
        assert loading_cycle_table(mono) == [] and cycles_markdown([]) == ""
        assert "| 1 | 5.500 | 5.186 |" in cycles_markdown(loading_cycle_table(path))
        load = c["branch"] == BRANCH_LOADING
        np.testing.assert_allclose(c["strain"][load], m["strain"], rtol=0, atol=1e-14)
        first = int(np.argmax(c["cycle"][load] == 0)) + 1
        np.testing.assert_array_equal(c["stress"][load][:first], m["stress"][:first])
        np.testing.assert_allclose(c["stress"][load], m["stress"], rtol=1e-5)
        with h5py.File(mono) as f:
            np.testing.assert_allclose(ss, f["states/e0.0300/stress"][:], rtol=1e-5,
                                       atol=1e-6)


@needs_freefem
@pytest.mark.freefem
def test_a_resumed_loading_replays_the_whole_cycle(tmp_path):
    """Checkpoints are written on load steps only: resumed from the one at a cycle's start,
    the loading does the cycle again and ends with the uninterrupted run's curve."""
    from cemgran.loading import latest_checkpoint, load_stage

    cfg, path0 = run_block(tmp_path, (0.02, 0.055))
    work = tmp_path / "loading"
    start = cycle_schedule(cfg)[0].start
    branch, _ = step_branches(cfg)
    ckpts = sorted(int(p.name.split("_")[1]) for p in (work / "ckpt").glob("step_*"))
    assert ckpts and all(branch[k] == BRANCH_LOADING for k in ckpts)
    assert start in ckpts
    with h5py.File(path0) as f:
        stress0 = f["curve/stress"][:]
        branch0 = f["curve/branch"][:]
    for k in ckpts:
        if k > start:
            shutil.rmtree(work / "ckpt" / f"step_{k}")
    assert latest_checkpoint(work) == start
    path = load_stage(cfg, tmp_path, resume=True)
    with h5py.File(path) as f:
        assert f.attrs["resumed_from_step"] == start
        np.testing.assert_array_equal(f["curve/branch"][:], branch0)
        np.testing.assert_allclose(f["curve/stress"][:], stress0, rtol=1e-13)


@needs_freefem
@pytest.mark.freefem
def test_a_bottom_state_is_probed_at_its_own_strain(tmp_path):
    from cemgran.probing import probe_stage

    cfg, path = run_block(tmp_path, (0.02,), **{"loading.cycle_bottom_states": True,
                                                "loading.states": (0.0, 0.02)})
    with h5py.File(path) as f:
        bottom = float(f["states/e0.0200-bottom"].attrs["strain"])
        assert set(f["states"]) == {"initial", "e0.0200", "e0.0200-bottom"}
    assert 0.005 < bottom < 0.015
    probe = probe_stage(cfg, tmp_path, "e0.0200-bottom", cfg.probe.frequencies_MHz[0], "y")
    with h5py.File(probe) as f:
        assert f.attrs["state"] == "e0.0200-bottom"
        assert float(f.attrs["strain"]) == pytest.approx(bottom, rel=1e-12)
        assert float(f.attrs["thickness_mm"]) == pytest.approx(cfg.cell.height * (1 - bottom),
                                                               rel=1e-9)


# ----------------------------------------------------------------------------- small


@pytest.fixture(scope="module")
def small_cycles(tmp_path_factory):
    from cemgran.loading import load_stage
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    d = tmp_path_factory.mktemp("small_cycles")
    cfg = with_values(preset("small"), {
        "loading.final_strain": 0.012, "loading.n_steps": 15,
        "loading.states": (0.0, 0.004, 0.008, 0.012),
        "loading.cycles": (0.004, 0.008, 0.012),
        "loading.cycle_unload_steps": 4, "loading.cycle_reload_steps": 2})
    pack_stage(cfg, d)
    mesh_stage(cfg, d)
    return cfg, load_stage(cfg, d)


@needs_freefem
@pytest.mark.freefem
@pytest.mark.slow
def test_small_loses_unloading_stiffness_as_its_bonds_damage(small_cycles):
    """small's cycles at 0.4, 0.8 and 1.2 %. Each unloading is stiffer than the loading that
    led to it, and the sample loses unloading stiffness as its bonds damage: M_unload falls
    and d_static rises with the strain (measured M_unload 17.38, 14.37, 12.20 GPa against
    M0 17.47, d_static 0.5, 17.7, 30.2 %, d_ave 0.004, 0.46, 0.77 %: docs/cycles.md). The
    wall beads rest on the walls from the start, and no wall contact forms or opens."""
    cfg, path = small_cycles
    c = read_cycle_curve(path)
    rows = cycle_table(cycle_branches(c["strain"], c["stress"], c["branch"], c["cycle"],
                                      c["d_ave"]), c["M0_MPa"])
    assert len(rows) == len(cfg.loading.cycles)
    with h5py.File(path) as f:
        assert f.attrs["completed"] == 1 and f.attrs["n_remeshes"] == 0
        assert float(f["curve/strain"][-1]) == pytest.approx(cfg.loading.final_strain)
        contact = f["curve/contact_length"][:]
    load = np.nonzero(c["branch"] == BRANCH_LOADING)[0]
    e_log = -np.log1p(-c["strain"])
    for r in rows:
        k = load[np.nonzero(c["cycle"][load] == r["cycle"])[0][-1]]     # the start row
        prev = load[np.searchsorted(load, k) - 1]                         # the load row before
        tangent = (c["stress"][k] - c["stress"][prev]) / (e_log[k] - e_log[prev])
        assert r["M_unload_MPa"] > tangent
        assert 0.45 <= r["bottom_stress_fraction"] <= 0.6
        # the reloading ends where the cycle started
        back = np.nonzero((c["cycle"] == r["cycle"]) & (c["branch"] == BRANCH_RELOADING))[0]
        assert c["strain"][back[-1]] == pytest.approx(r["strain"], abs=1e-12)
    assert np.all(np.diff([r["M_unload_MPa"] for r in rows]) < 0)
    assert np.all(np.diff([r["d_static"] for r in rows]) > 0)
    assert rows[0]["d_static"] == pytest.approx(0.0, abs=0.02)     # an elastic cycle
    assert np.all(np.diff([r["d_ave"] for r in rows]) > 0)
    assert np.all(contact == 0)


def test_the_figures_draw_the_cycles():
    from matplotlib.figure import Figure

    from cemgran.figures.cycles import plot_cycle_curve, plot_cycle_damage

    m0, e0 = 10000.0, 0.004
    s0 = m0 * -math.log1p(-e0)
    eps, sig = elastic_branch(9000.0, e0, s0, 4)
    strain = [0.0, 0.002, e0, *eps, *eps[::-1][1:], e0, 0.006]
    # the top of the unloading falls faster (bonds flowing on), its lower half is elastic
    down = sig - np.array([10.0, 20.0, 30.0, 30.0])
    stress = [0.0, m0 * -math.log1p(-0.002), s0, *down, *sig[::-1][1:], s0, s0 + 20]
    branch = [0, 0, 0] + [1] * 4 + [2] * 4 + [0]
    cycle = [-1, -1, 0] + [0] * 8 + [-1]
    rows = cycle_table(cycle_branches(strain, stress, branch, cycle, [0.0] * 12), m0,
                       [{"name": "e0.0040", "strain": e0, "d_macro": 0.08}])
    fig = plot_cycle_curve(strain, stress, branch, cycle, table=rows)
    assert isinstance(fig, Figure)
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert {"loading", "unloading", "reloading", "M_unload"} <= set(labels)
    # the M_unload line goes through the bottom of the branch, the rows it was fitted to
    line = next(ln for ln in fig.axes[0].get_lines() if ln.get_label() == "M_unload")
    np.testing.assert_allclose(line.get_xdata()[0], 100 * eps[-1], rtol=1e-12)
    np.testing.assert_allclose(line.get_ydata()[0], down[-1], rtol=1e-12)
    np.testing.assert_allclose(line.get_ydata()[-1], s0 - 30.0, rtol=1e-9)
    fig = plot_cycle_damage(rows, d_ave_curve=([0.0, 0.002, e0], [0.0, 0.0, 0.0]))
    d = {ln.get_label(): ln.get_ydata() for ln in fig.axes[0].get_lines()}
    np.testing.assert_allclose(d["d_static = 1 − M_unload/M0"], [10.0], rtol=1e-9)
    np.testing.assert_allclose(d["d_macro (waves, eq. 1)"], [8.0])
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert sum("d_ave" in t for t in legend) == 1, legend
