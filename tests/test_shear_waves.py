"""Shear-wave probing: the S pulse, the S picker, Vs, Vp/Vs and the shear damage.

Verification: in a homogeneous block the S probe's boundary conditions (no-slip receiving
wall, lateral walls holding the displacement along the probing axis) admit the plane shear
wave exactly, so it travels at √(μ/ρ) along either axis and doubles on the receiving wall.
The picker is checked on synthetic traces where a P-converted precursor arrives first.
"""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from cemgran import damage, dvv
from cemgran.config import ConfigError, preset, validate, with_value
from cemgran.measure import shear_markdown, shear_summary, shear_time_of_flight
from cemgran.probing import (
    WaveMaterials,
    _stage_arguments,
    auto_duration,
    coherent_fraction,
    probe_dir,
    probe_key,
    probe_tasks,
    pulse,
    run_wave,
)

needs_freefem = pytest.mark.skipif(shutil.which("FreeFem++") is None, reason="no FreeFem++")

F = 1.5                      # MHz
T = np.arange(0, 12, 1 / (40 * F))


def received(*arrivals: tuple[float, float]) -> np.ndarray:
    """A trace of single-sine pulses: (delay µs, amplitude MPa) each."""
    return sum(pulse(T - delay, F, amp) for delay, amp in arrivals)


# ----------------------------------------------------------------------------- the picker


def test_picker_finds_the_s_arrival_behind_a_strong_p_precursor_of_the_same_sign():
    tof_p, tof_s = 2.0, 3.4                         # Vp/Vs = 1.7
    trace = received((tof_p, 1.6), (tof_s, 2.0))     # the precursor at 80 % of the S
    src = pulse(T, F)
    # a first-peak picker takes the precursor for the S arrival
    assert dvv.time_of_flight(trace, T, src, 0.5, 0.125 / F) == pytest.approx(tof_p, abs=2e-3)
    pick = shear_time_of_flight(trace, T, src, F, p_tof_us=tof_p)
    assert pick["tof_us"] == pytest.approx(tof_s, abs=2e-3)
    assert pick["amplitude"] == pytest.approx(2.0, rel=0.01)
    assert pick["search_start_us"] == pytest.approx(0.25 / F + tof_p + 0.25 / F, abs=2e-3)


def test_picker_leaves_out_an_inverted_precursor_and_its_second_lobe():
    tof_p, tof_s = 2.0, 3.4
    trace = received((tof_p, -0.8), (tof_s, 2.0))    # its second lobe is of the source's sign
    for threshold in (1.0, 0.5):                     # 0.8 is below half the S arrival
        pick = shear_time_of_flight(trace, T, pulse(T, F), F, p_tof_us=tof_p,
                                    threshold=threshold)
        assert pick["tof_us"] == pytest.approx(tof_s, abs=2e-3)


def test_picker_ends_its_search_before_a_reflected_p_wave_can_return():
    tof_p, tof_s = 2.0, 3.4
    trace = received((tof_p, 0.5), (tof_s, 2.0), (6.3, 3.0))    # a louder coda at 3.15 tof_P
    src = pulse(T, F)
    pick = shear_time_of_flight(trace, T, src, F, p_tof_us=tof_p)
    assert pick["tof_us"] == pytest.approx(tof_s, abs=2e-3)
    assert pick["search_end_us"] == pytest.approx(0.25 / F + 3 * tof_p + 0.25 / F, abs=2e-3)
    # without the window's end the coda would be the largest lobe
    assert shear_time_of_flight(trace, T, src, F, p_tof_us=tof_p, p_transits=4.0)[
        "tof_us"] == pytest.approx(6.3, abs=2e-3)


def test_picker_follows_the_source_polarity():
    # a negative pulse arrives negative: the picker looks for lobes of the source's sign
    trace = received((1.0, 0.9), (2.5, -2.0))
    pick = shear_time_of_flight(trace, T, -pulse(T, F), F, p_tof_us=1.0)
    assert pick["tof_us"] == pytest.approx(2.5, abs=2e-3)
    assert pick["amplitude"] == pytest.approx(-2.0, rel=0.01)


def test_picker_without_p_arrival_is_the_first_peak_of_the_source_polarity():
    trace = received((2.7, 2.0))
    src = pulse(T, F)
    pick = shear_time_of_flight(trace, T, src, F)
    assert pick["tof_us"] == pytest.approx(dvv.time_of_flight(trace, T, src, 0.5, 0.125 / F),
                                           abs=1e-9)
    assert pick["tof_us"] == pytest.approx(2.7, abs=2e-3)


def test_picker_rejects_bad_input_by_name():
    src = pulse(T, F)
    trace = received((2.0, 1.0))
    for kwargs, name in (({"threshold": 0.0}, "threshold"), ({"guard_periods": -1}, "guard"),
                         ({"p_tof_us": -2.0}, "p_tof_us"), ({"p_transits": 1.0}, "p_transits")):
        with pytest.raises(ValueError, match=name):
            shear_time_of_flight(trace, T, src, F, **kwargs)
    with pytest.raises(ValueError, match="frequency_MHz"):
        shear_time_of_flight(trace, T, src, 0.0)
    with pytest.raises(ValueError, match="no arrival"):
        shear_time_of_flight(trace, T, src, F, p_tof_us=11.0)    # nothing after the P time


def test_shear_damage_is_eq1_for_the_shear_modulus():
    # a uniform damage d scales μ, so Vs by √(1 − d): d_macro,S gives d back
    assert damage.d_macro_shear(math.sqrt(1 - 0.3), 1.0, 0.0) == pytest.approx(0.3)
    # the compaction raises the density as 1/(1 − ε), as in eq. (1)
    assert damage.d_macro_shear(1.0, 1.0, 0.01) == pytest.approx(1 - 1 / 0.99)


# ----------------------------------------------------------------------------- config, names


def test_polarisations_default_to_the_papers_p_probes(tmp_path):
    cfg = preset("paper")
    assert cfg.probe.polarisations == ("P",)
    assert {t[3] for t in probe_tasks(cfg, tmp_path)} == {"P"}
    both = with_value(cfg, "probe.polarisations", ("P", "S"))
    tasks = probe_tasks(both, tmp_path)
    assert [t[3] for t in tasks] == ["P", "P", "S", "S"]    # initial at 0.15 and 1.5 MHz
    assert probe_dir(tmp_path, "initial", 0.15, "y").name == "initial-0.15-y"
    assert probe_dir(tmp_path, "initial", 0.15, "y", "S").name == "initial-0.15-y-S"
    for bad in (("P", "SH"), (), ("S", "S")):
        with pytest.raises(ConfigError, match="probe.polarisations"):
            validate(with_value(cfg, "probe.polarisations", bad))


def test_a_p_probe_key_has_no_polarisation_and_an_s_probe_key_differs(tmp_path):
    from cemgran.meshing import mesh_stage

    cfg = preset("block")
    mesh_stage(cfg, tmp_path)
    p_args = _stage_arguments(cfg, tmp_path, "initial", 1.5, "y")
    s_args = _stage_arguments(cfg, tmp_path, "initial", 1.5, "y", polarisation="S")
    assert "polarisation" not in p_args and s_args["polarisation"] == "S"
    assert probe_key(p_args) != probe_key(s_args)
    # the S record covers 3 transits at the slower S speed (the bond's), the P one at the
    # bond's P speed
    mats = WaveMaterials.from_config(cfg)
    for args, speed in ((p_args, mats.cp_bond), (s_args, mats.cs_bond)):
        duration = auto_duration(cfg.cell.height, speed, 1.5)
        assert args["nsteps"] == math.ceil(duration / args["dt_us"] - 1e-9)


def test_s_probes_get_references_of_their_own(tmp_path):
    import h5py

    from cemgran.probing import reference_tasks

    def probe(name, state, kind, pol):
        path = tmp_path / name / "probe.h5"
        path.parent.mkdir()
        with h5py.File(path, "w") as h:
            h.attrs.update({"fem_wave_mesh_kind": kind, "frequency_MHz": 1.5,
                            "direction": "y", "state": state, "mesh_source": "loading",
                            **({"polarisation": pol} if pol else {})})
        return path

    files = [probe("a", "initial", 2, None), probe("b", "e0.0100", 1, None),
             probe("c", "initial", 2, "S"), probe("d", "e0.0100", 0, "S")]
    # a P probe's reference as before; the S state on its own mesh gets an S reference
    assert reference_tasks(files) == [(1.5, "y", 1), (1.5, "y", 0, "S")]


# ----------------------------------------------------------------------------- FreeFEM


@pytest.fixture(scope="module")
def block_s(tmp_path_factory):
    """S probes of the bond block along y and x (1.5 MHz, 20 receivers, 80 steps a period).

    At the default 40 steps a period, Newmark's phase error steepens the pulse over the
    2 mm along x (2.9 wavelengths): its peak on the wall comes out 2.15 instead of 2
    (Vs still within 0.2 %); at 80 steps, 2.02 and 0.06 %.
    """
    from cemgran.meshing import mesh_stage

    cfg = preset("block")
    out = tmp_path_factory.mktemp("block_s")
    mesh_stage(cfg, out)
    mats = WaveMaterials.from_config(cfg)
    res = {}
    for d in ("y", "x"):
        L = cfg.cell.height if d == "y" else cfg.cell.width
        res[d] = run_wave(out / d, out / "mesh" / "wave.msh", materials=mats, frequency_MHz=F,
                          direction=d, duration_us=L / mats.cs_bond + 1 / F, n_receivers=20,
                          polarisation="S", dt_us=1 / (80 * F))
    return cfg, mats, res


def _vs(res) -> float:
    trace = res.traces[res.receiver_region > 0].mean(axis=0)
    tof = shear_time_of_flight(trace, res.time, res.source, F)["tof_us"]
    return res.summary["thickness_mm"] / tof


@needs_freefem
@pytest.mark.freefem
def test_block_shear_speed_is_sqrt_mu_over_rho_along_both_axes(block_s):
    _, mats, res = block_s
    cs = mats.cs_bond                       # 1.047 mm/µs
    vy, vx = _vs(res["y"]), _vs(res["x"])
    assert vy == pytest.approx(cs, rel=0.005)
    assert vx == pytest.approx(cs, rel=0.005)
    assert vx == pytest.approx(vy, rel=0.005)
    for r in res.values():
        assert r.polarisation == "S"
        # a plane front: every receiver records the same σ_xy, doubled on the clamped wall
        assert coherent_fraction(r.traces) > 0.999
        assert r.traces.mean(0).max() == pytest.approx(2.0, rel=0.03)


@needs_freefem
@pytest.mark.freefem
def test_uniform_damage_gives_it_back_as_the_shear_damage(tmp_path, block_s):
    from cemgran.freefem import run

    _, mats, res = block_s
    d = 0.36
    (tmp_path / "mk.edp").write_text(
        'load "gmsh"\nmesh Th = square(2, 20, [0.1*x, y]);\nTh = change(Th, fregion = 100001);\n'
        f'savemesh(Th, "col.msh");\nfespace Dh(Th, P1dc);\nDh dd = {d};\n'
        '{ ofstream o("d.txt"); o << dd[]; }\n')
    run(tmp_path / "mk.edp")
    speeds = []
    for dmg in (None, tmp_path / "d.txt"):
        r = run_wave(tmp_path / ("d" if dmg else "u"), tmp_path / "col.msh", materials=mats,
                     frequency_MHz=F, damage_file=dmg, n_receivers=4, polarisation="S",
                     duration_us=1.0 / (0.7 * mats.cs_bond) + 1 / F)
        speeds.append(_vs(r))
    assert speeds[0] == pytest.approx(mats.cs_bond, rel=0.005)
    assert damage.d_macro_shear(speeds[1], speeds[0], 0.0) == pytest.approx(d, abs=0.005)


# ----------------------------------------------------------------------------- report pieces


ROWS = [{"name": n, "direction": "y", "frequency_MHz": f, "strain": e, "Vs_mps": vs,
         "Vp_mps": vp, "Vp_over_Vs": vp / vs, "dVs_over_Vs": vs / 1300 - 1,
         "d_macro_S": 1 - (vs / 1300) ** 2 / (1 - e), "d_macro": 0.01, "d_ave": 0.002,
         "wave_mesh": "graded"}
        for f in (0.75, 1.5)
        for n, e, vs, vp in (("initial", 0.0, 1300.0, 2300.0), ("e0.0040", 0.004, 1250.0,
                                                                  2250.0))]


def test_shear_summary_and_table_carry_units_and_every_row():
    assert shear_summary({}) is None and shear_markdown({}) == ""
    summ = shear_summary({"shear": ROWS})
    assert len(summ["rows"]) == 4 and summ["units"]["Vs_mps"] == "m/s"
    assert summ["rows"][1]["Vp_over_Vs"] == pytest.approx(1.8)
    md = shear_markdown({"shear": ROWS})
    assert md.count("\n| e0.0040 | y |") == 2 and "1.8000" in md


def test_shear_figures_draw_one_curve_per_direction_and_frequency():
    from cemgran.figures.shear import plot_shear_damage, plot_vp_over_vs

    fig = plot_vp_over_vs(ROWS)
    ax = fig.axes[0]
    assert len(ax.lines) == 3                          # 0.75, 1.5 MHz and the √2 line
    assert ax.lines[0].get_ydata()[1] == pytest.approx(1.8)
    fig = plot_shear_damage(ROWS)
    assert len(fig.axes[0].lines) == 5                 # d_S, d_P at two frequencies, d_ave
    with pytest.raises(ValueError, match="rows"):
        plot_vp_over_vs([])


# ----------------------------------------------------------------------------- small


@pytest.fixture(scope="module")
def small_shear(tmp_path_factory):
    """The ``small`` sample loaded to 0.2 % in 2 steps (elastic), probed along y with P and
    S pulses at 0.75 and 1.5 MHz at strain 0 and 0.2 %, measured."""
    import json

    from cemgran import api

    cfg = preset("small")
    for key, value in (("loading.final_strain", 0.002), ("loading.n_steps", 2),
                       ("loading.checkpoint_every", 2),
                       ("loading.states", (0.0, 0.002)), ("probe.polarisations", ("P", "S")),
                       ("probe.n_receivers", 50)):
        cfg = with_value(cfg, key, value)
    cfg = validate(cfg)
    out = tmp_path_factory.mktemp("small_shear")
    for stage in ("pack", "mesh", "load", "probe", "measure"):
        api.run_stage(stage, cfg, out)
    return cfg, out, json.loads((out / "analysis.json").read_text())


@needs_freefem
@pytest.mark.freefem
@pytest.mark.slow
def test_small_vp_over_vs_is_finite_and_above_sqrt2_at_every_state(small_shear):
    cfg, out, analysis = small_shear
    rows = analysis["shear"]
    assert {(r["name"], r["frequency_MHz"]) for r in rows} == {
        (s, f) for s in ("initial", "e0.0020") for f in (0.75, 1.5)}
    for r in rows:
        assert math.isfinite(r["Vp_over_Vs"]) and r["Vp_over_Vs"] > math.sqrt(2), r
        # the picked S arrival comes after the P arrival, within the phases' S speeds
        assert r["Vs_mps"] < r["Vp_mps"]
        m = WaveMaterials.from_config(cfg)
        assert 1e3 * m.cs_bond < r["Vs_mps"] < 1e3 * m.cs_grain
        assert math.isfinite(r["d_macro_S"])
    for r in rows:
        if r["name"] == "initial":
            assert r["d_macro_S"] == 0 and r["dVs_over_Vs"] == 0
    # the P table is the P probes' alone: the S probes change nothing in it
    assert {r["name"] for r in analysis["states"]} == {"initial", "e0.0020"}
    assert (out / "probes" / "e0.0020-1.5-y-S" / "probe.h5").is_file()
