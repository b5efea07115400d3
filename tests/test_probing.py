"""Wave probing: unit tests and verification against analytic wave speeds.

The verification cases are one-dimensional by construction (frictionless lateral walls, a
uniform normal traction): the pulse travels at sqrt(M/ρ) and doubles on the rigid wall.
Time of flight is measured on the receiver-averaged trace by a first-peak picker of this
file (a least-squares parabola over ±1/8 period around the first peak, which averages out
the high-frequency numerical ringing that a three-sample peak would follow).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from cemgran import probing
from cemgran.config import ConfigError, Material, preset, with_value
from cemgran.freefem import FreeFemError, run
from cemgran.probing import (
    WaveMaterials,
    auto_dt,
    auto_duration,
    coherent_fraction,
    probe_dir,
    probe_tasks,
    pulse,
    read_freefem_mesh,
    receiver_bead,
    run_wave,
    state_mesh_notice,
    state_strain,
    wave_mesh_notice,
)

needs_freefem = pytest.mark.skipif(shutil.which("FreeFem++") is None, reason="no FreeFem++")
EDP = Path(__file__).resolve().parent.parent / "edp"


def first_peak_time(t: np.ndarray, s: np.ndarray, frequency_MHz: float,
                    threshold: float = 0.5, half_window: float = 0.125) -> float:
    """Time of the first peak above ``threshold``·max, refined by a windowed parabola, µs."""
    t, s = np.asarray(t, float), np.asarray(s, float)
    i = int(np.argmax(s > threshold * s.max()))
    while i + 1 < len(s) and s[i + 1] >= s[i]:
        i += 1
    tc = t[i]
    for _ in range(3):
        m = np.abs(t - tc) <= half_window / frequency_MHz
        p = np.polyfit(t[m] - tc, s[m], 2)
        tc = tc - p[1] / (2 * p[0])
    return float(tc)


def time_of_flight(res, f: float) -> float:
    """First-peak delay between the source and the mean receiver trace, µs."""
    inside = res.receiver_region > 0
    trace = res.traces[inside].mean(axis=0)
    return first_peak_time(res.time, trace, f) - first_peak_time(res.time, res.source, f)


def freefem_mesh(tmp: Path, name: str, body: str) -> Path:
    """Write and run a tiny FreeFEM program that saves ``name.msh``; return the mesh."""
    prog = tmp / f"{name}.edp"
    prog.write_text(body + f'\nsavemesh(Th, "{name}.msh");\n')
    run(prog)
    return tmp / f"{name}.msh"


def column(tmp: Path, H: float, ny: int, region: str = "100001", name: str = "col") -> Path:
    """A thin column 0.1 mm wide, ``ny`` cells high (labels 1-4 as the contract)."""
    return freefem_mesh(tmp, name, f"mesh Th = square(2, {ny}, [0.1*x, {H}*y]);\n"
                                   f"Th = change(Th, fregion = {region});")


# ----------------------------------------------------------------------------- unit


def test_pulse_is_one_sine_period():
    f = 1.5
    t = np.linspace(-1, 2, 3001)
    p = pulse(t, f, 2.0)
    assert p[t < 0].max() == 0 and p[t > 1 / f].max() == 0
    assert np.isclose(p.max(), 2.0, atol=1e-4)
    assert np.isclose(t[np.argmax(p)], 1 / (4 * f), atol=2e-3)
    assert np.isclose(t[np.argmin(p)], 3 / (4 * f), atol=2e-3)


def test_auto_time_step_and_duration():
    assert auto_dt(1.5) == pytest.approx(1 / 60)
    # 3 transits of 10 mm at the bond speed plus the pulse
    assert auto_duration(10.0, 2.0788, 0.15) == pytest.approx(30 / 2.0788 + 1 / 0.15)


def test_material_speeds_are_the_papers():
    cfg = preset("paper")
    m = WaveMaterials.from_config(cfg)
    assert m.cp_bond == pytest.approx(2.079, abs=5e-4)     # mm/µs = km/s
    assert m.cp_grain == pytest.approx(5.215, abs=5e-4)
    g = WaveMaterials.uniform(Material())
    assert g.cp_bond == g.cp_grain == pytest.approx(5.215, abs=5e-4)


def test_receiver_bead_index():
    bead = receiver_bead(np.array([0, 1, 7, 100001, 100050, 382]))
    assert bead.tolist() == [-1, 0, 6, -1, -1, 381]


def test_state_names_and_probe_dir(tmp_path):
    cfg = preset("paper")
    assert state_strain(cfg, "initial") == 0
    assert state_strain(cfg, "e0.0051") == pytest.approx(0.0051)
    with pytest.raises(ConfigError, match="state"):
        state_strain(cfg, "middle")
    assert probe_dir(tmp_path, "initial", 0.15, "y").name == "initial-0.15-y"
    assert probe_dir(tmp_path, "e0.0051", 1.5, "x").name == "e0.0051-1.5-x"
    # a state where a loading stopped: its exact strain, from its fields
    stop = tmp_path / "loading" / "states" / "e0.0193"
    stop.mkdir(parents=True)
    (stop / "fields.txt").write_text("strain 0.019311 d_int 0.1 d_int_clipped 0.1\n")
    assert state_strain(cfg, "e0.0193", tmp_path) == 0.019311
    assert state_strain(cfg, "e0.0193") == pytest.approx(0.0193)


def test_probe_tasks_cover_states_frequencies_directions(tmp_path):
    cfg = preset("paper-x")
    for name in ("e0.0040", "e0.0080"):
        d = tmp_path / "loading" / "states" / name
        d.mkdir(parents=True)
        (d / "mesh.msh").write_text("0 0 0\n")
        (d / "damage.txt").write_text("0\n")
    tasks = probe_tasks(cfg, tmp_path)
    assert [t[0] for t in tasks[::2]] == ["initial", "e0.0040", "e0.0080"]
    assert {t[2] for t in tasks} == {"x", "y"} and {t[1] for t in tasks} == {0.15}


def test_bad_inputs_are_rejected_before_running(tmp_path):
    m = WaveMaterials.from_config(preset("block"))
    mesh = tmp_path / "m.msh"
    mesh.write_text("0 0 0\n")
    with pytest.raises(ConfigError, match="direction"):
        run_wave(tmp_path, mesh, materials=m, frequency_MHz=1.5, direction="z", nsteps=3)
    with pytest.raises(ConfigError, match="frequency_MHz"):
        run_wave(tmp_path, mesh, materials=m, frequency_MHz=-1, nsteps=3)
    with pytest.raises(ConfigError, match="dt_us"):
        run_wave(tmp_path, mesh, materials=m, frequency_MHz=1.5, dt_us=0.2, nsteps=3)
    with pytest.raises(FileNotFoundError, match="cemgran"):
        run_wave(tmp_path, tmp_path / "none.msh", materials=m, frequency_MHz=1.5, nsteps=3)


def test_coherent_fraction_separates_front_from_coda():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 10, 2001)
    front = np.tile(np.sin(2 * np.pi * t), (50, 1))
    assert coherent_fraction(front) == pytest.approx(1.0)
    coda = rng.standard_normal((50, len(t)))
    assert coherent_fraction(coda) == pytest.approx(1 / 50, rel=0.2)
    mixed = front + coda
    assert coherent_fraction(mixed, t < 5) == pytest.approx(1 / 3, rel=0.2)  # 0.5 / 1.5


def test_first_peak_picker_on_a_sampled_pulse():
    f, t0 = 1.5, 0.4321
    t = np.arange(0, 3, 1 / (40 * f))
    s = 2 * pulse(t - t0, f) + 0.01 * np.sin(2 * np.pi * 17 * f * t)   # ringing
    assert first_peak_time(t, s, f) == pytest.approx(t0 + 1 / (4 * f), abs=2e-3 / f)


# ----------------------------------------------------------------------------- FreeFEM


def _bond_and_glass():
    cfg = preset("block")
    return cfg, WaveMaterials.from_config(cfg), WaveMaterials.uniform(cfg.beads)


@needs_freefem
@pytest.mark.freefem
@pytest.mark.parametrize("material, direction", [("bond", "y"), ("glass", "x")])
def test_block_speed_is_sqrt_M_over_rho(tmp_path, material, direction):
    from cemgran.meshing import mesh_stage

    cfg, bond, glass = _bond_and_glass()
    mesh_stage(cfg, tmp_path)
    mats = bond if material == "bond" else glass
    c = mats.cp_bond                        # 2.079 (bond) / 5.215 (glass) mm/µs
    f = 1.5
    L = cfg.cell.height if direction == "y" else cfg.cell.width
    res = run_wave(tmp_path / "p", tmp_path / "mesh" / "wave.msh", materials=mats,
                   frequency_MHz=f, direction=direction, duration_us=L / c + 1 / f,
                   n_receivers=20)
    assert res.summary["thickness_mm"] == pytest.approx(L)
    assert res.traces.shape == (20, len(res.time))
    assert np.all(res.receiver_region == 100001)
    # the direct wave doubles on the rigid wall
    assert res.traces.mean(0).max() == pytest.approx(2.0, rel=0.03)
    assert L / time_of_flight(res, f) == pytest.approx(c, rel=0.005)


@needs_freefem
@pytest.mark.freefem
def test_uniform_damage_scales_speed_as_sqrt_one_minus_d(tmp_path):
    _, bond, _ = _bond_and_glass()
    mesh = column(tmp_path, 1.0, 20)
    f, speeds = 1.5, {}
    for d in (0.0, 0.19, 0.64):
        dmg = tmp_path / f"d{d}.txt"
        run_prog = tmp_path / f"dmg{d}.edp"
        run_prog.write_text(f'mesh Th = readmesh("col.msh");\nfespace Dh(Th, P1dc);\n'
                            f'Dh d = {d};\n{{ ofstream o("d{d}.txt"); o << d[]; }}\n')
        run(run_prog)
        res = run_wave(tmp_path / f"p{d}", mesh, materials=bond, frequency_MHz=f,
                       damage_file=dmg, duration_us=1.0 / (bond.cp_bond * 0.6) + 1 / f,
                       n_receivers=4)
        assert res.summary["damage_integral_mm2"] == pytest.approx(0.1 * d, rel=1e-9)
        speeds[d] = 1.0 / time_of_flight(res, f)
    assert speeds[0.0] == pytest.approx(bond.cp_bond, rel=0.005)
    for d in (0.19, 0.64):
        assert speeds[d] / speeds[0.0] == pytest.approx(math.sqrt(1 - d), rel=0.005)


@needs_freefem
@pytest.mark.freefem
def test_energy_is_constant_after_the_pulse(tmp_path):
    # A bead in a damaged bond matrix: heterogeneous, reflections everywhere, no absorption.
    cfg, _, _ = _bond_and_glass()
    mesh = freefem_mesh(tmp_path, "bead", BEAD_IN_MATRIX)
    dmg = tmp_path / "d.txt"
    (tmp_path / "d.edp").write_text('mesh Th = readmesh("bead.msh");\nfespace Dh(Th, P1dc);\n'
                                    'Dh d = 0.5*y;\n{ ofstream o("d.txt"); o << d[]; }\n')
    run(tmp_path / "d.edp")
    f = 1.5
    res = run_wave(tmp_path / "p", mesh, materials=WaveMaterials.from_config(cfg),
                   frequency_MHz=f, direction="y", damage_file=dmg, nsteps=300,
                   energy_every=1, n_receivers=10)
    t, E = res.energy[:, 0], res.energy[:, 1]
    after = E[t > 1 / f + 1e-9]
    assert after.max() > 0
    assert (after.max() - after.min()) / after.max() < 1e-6
    # during the pulse the source does work: the energy grows from 0
    assert E[t < 0.5 / f].max() < after.max()


@needs_freefem
@pytest.mark.freefem
def test_an_interrupted_probe_goes_on_from_its_checkpoint(tmp_path):
    # A probe stopped in its time loop (-stop-after: as a kill would, no summary) and run
    # again goes on from its last complete checkpoint, and its records equal an
    # uninterrupted probe's: the traces, the energy and the snapshots (to 1e-10 of their
    # largest value: two uninterrupted probes of 550k dofs differ by 5e-12 of it,
    # bench_probe_checkpoint.py; a wrong state would be off by the signal itself).
    cfg, _, _ = _bond_and_glass()
    mesh = freefem_mesh(tmp_path, "bead", BEAD_IN_MATRIX)
    args = dict(materials=WaveMaterials.from_config(cfg), frequency_MHz=1.5, direction="y",
                nsteps=120, energy_every=1, n_receivers=10, snapshot_steps=(30, 90),
                checkpoint_every=20)
    full = run_wave(tmp_path / "full", mesh, **args)
    assert full.summary["resumed_from_step"] == 0
    assert not list((tmp_path / "full").glob("checkpoint*"))    # removed once done

    def interrupt(name, after, **more):
        # the probe's own program, stopped after step `after`, its checkpoints left behind
        work = tmp_path / name
        sha = run_wave(work, mesh, **{**args, **more}).program_sha256
        (work / probing.CHECKPOINT_KEY).write_text(probing.checkpoint_key(sha, work) + "\n")
        with pytest.raises(FreeFemError):
            run(work / "wave.edp", args=["-stop-after", str(after)])
        return work

    def same(a, b):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * np.abs(b).max())

    work = interrupt("cut", 70)
    assert sorted(probing._checkpoint_step(work / n) for n in probing.CHECKPOINT_SLOTS) == [40, 60]
    assert len((work / "traces.txt").read_text().splitlines()) == 71
    res = run_wave(work, mesh, **args)
    assert res.summary["resumed_from_step"] == 60
    same(res.traces, full.traces)
    same(res.energy, full.energy)
    assert len(res.snapshots) == 2
    for (ta, va), (tb, vb) in zip(res.snapshots, full.snapshots):
        assert ta == tb
        same(va, vb)

    # a checkpoint cut short by the kill is passed over for the slot before it
    work = interrupt("torn", 70)
    slot = next(n for n in probing.CHECKPOINT_SLOTS if probing._checkpoint_step(work / n) == 60)
    text = (work / slot).read_bytes()
    (work / slot).write_bytes(text[: len(text) // 2])
    res = run_wave(work, mesh, **args)
    assert res.summary["resumed_from_step"] == 40
    same(res.traces, full.traces)

    # by time (checkpoint_every 0): here after every step, so the last one is step 70's
    timed = {"checkpoint_every": 0, "checkpoint_seconds": 1e-9}
    work = interrupt("timed", 70, **timed)
    assert sorted(probing._checkpoint_step(work / n) for n in probing.CHECKPOINT_SLOTS) == [69, 70]
    res = run_wave(work, mesh, **{**args, **timed})
    assert res.summary["resumed_from_step"] == 70
    assert res.summary["checkpoints"] == 120 - 70 - 1     # none after the last step
    same(res.traces, full.traces)

    # another program (here a larger pulse) does not go on from this one's checkpoints
    work = interrupt("other", 70)
    res = run_wave(work, mesh, **{**args, "amplitude_MPa": 2.0})
    assert res.summary["resumed_from_step"] == 0
    np.testing.assert_allclose(res.traces, 2 * full.traces, rtol=1e-9, atol=1e-12)


BEAD_IN_MATRIX = """
border b1(t=0, 2) { x=t; y=0; label=1; }
border b2(t=0, 1) { x=2; y=t; label=2; }
border b3(t=2, 0) { x=t; y=1; label=3; }
border b4(t=1, 0) { x=0; y=t; label=4; }
border bc(t=0, 2*pi) { x=1+0.3*cos(t); y=0.5+0.3*sin(t); label=5; }
mesh Th = buildmesh(b1(30) + b2(15) + b3(30) + b4(15) + bc(30));
Th = change(Th, fregion = ((x-1)^2 + (y-0.5)^2 < 0.09) ? 1 : 100001);"""


@needs_freefem
@pytest.mark.freefem
def test_remeshing_keeps_regions_and_refines_bonds(tmp_path):
    cfg = preset("block")
    mesh = freefem_mesh(tmp_path, "bead", BEAD_IN_MATRIX)
    m = WaveMaterials.from_config(cfg)
    out = {}
    for bf in (1.0, 0.5):
        res = run_wave(tmp_path / f"p{bf}", mesh, materials=m, frequency_MHz=1.5, nsteps=2,
                       remesh_h=0.05, bond_size_factor=bf, n_receivers=4)
        out[bf] = res.summary
        assert res.summary["n_regions"] == 2
        assert res.summary["area_mm2"] == pytest.approx(2.0, rel=1e-3)
        # the bead keeps its area: the interface survives the re-meshing
        assert res.summary["bond_area_mm2"] == pytest.approx(2 - math.pi * 0.09, rel=0.01)
    # uniform: about area / (h² √3/4) triangles; refined bonds: (1/0.5)² more there
    assert out[1.0]["n_triangles"] == pytest.approx(2.0 / (0.05**2 * math.sqrt(3) / 4), rel=0.3)
    assert out[0.5]["n_triangles"] > 2.5 * out[1.0]["n_triangles"]


@needs_freefem
@pytest.mark.freefem
def test_arrival_time_converges_when_dt_and_h_are_halved(tmp_path):
    from cemgran.meshing import mesh_stage

    cfg, bond, _ = _bond_and_glass()
    f, tofs = 1.5, []
    for k, h in enumerate((0.05, 0.025)):
        c = with_value(cfg, "mesh.h_wave", h)
        mesh_stage(c, tmp_path / f"m{k}")
        # along x (2 mm): on 1 mm the first-peak picker's own scatter (±0.1 %) on the
        # unstructured mesh is of the order of the tolerance
        res = run_wave(tmp_path / f"p{k}", tmp_path / f"m{k}" / "mesh" / "wave.msh",
                       materials=bond, frequency_MHz=f, direction="x",
                       dt_us=auto_dt(f) / 2 ** k, duration_us=2.0 / bond.cp_bond + 1 / f,
                       n_receivers=10)
        tofs.append(time_of_flight(res, f))
    assert tofs[1] == pytest.approx(tofs[0], rel=0.002)          # measured 0.04 %
    assert 2.0 / tofs[1] == pytest.approx(bond.cp_bond, rel=0.002)


@needs_freefem
@pytest.mark.freefem
def test_laminate_speed_is_the_layered_average(tmp_path):
    # Glass / bond layers 0.05 mm thick (period 0.1 mm) stacked along y; at 0.5 MHz the
    # wavelength is 45 periods: the coherent wave sees the Backus (harmonic-M) medium,
    # 1/M = φ/M_g + (1-φ)/M_b with the mean density, far from the ray speed of the layers.
    # Measured on two thicknesses (3 and 6 mm): ΔL/Δt removes the boundary-layer offset of
    # the first peak (about 0.8 % on 3 mm), which is not a property of the medium.
    cfg, _, _ = _bond_and_glass()
    m = WaveMaterials.from_config(cfg)
    Mg, Mb = m.lambda_grain + 2 * m.mu_grain, m.lambda_bond + 2 * m.mu_bond
    c_backus = math.sqrt(1 / (0.5 / Mg + 0.5 / Mb) / (0.5 * (m.rho_grain + m.rho_bond)))
    c_ray = 1 / (0.5 / m.cp_grain + 0.5 / m.cp_bond)
    f, tof = 0.5, {}
    for H, ny in ((3.0, 120), (6.0, 240)):
        layers = "(int(floor(y/0.05 + 1e-9)) % 2 == 0) ? 1 : 100001"
        mesh = column(tmp_path, H, ny, layers, name=f"lam{ny}")
        res = run_wave(tmp_path / f"p{ny}", mesh, materials=m, frequency_MHz=f,
                       duration_us=H / c_backus + 1 / f, n_receivers=2)
        assert res.summary["bond_area_mm2"] == pytest.approx(0.05 * H, rel=1e-9)
        tof[H] = time_of_flight(res, f)
    c = 3.0 / (tof[6.0] - tof[3.0])
    assert c == pytest.approx(c_backus, rel=0.01)
    assert abs(c / c_ray - 1) > 0.2


@needs_freefem
@pytest.mark.freefem
@pytest.mark.parametrize("program", ["verify_wave_block.edp", "verify_wave_energy.edp"])
def test_verification_programs_pass(tmp_path, program):
    # The stand-alone programs check themselves (assert → exit 6); run copies in tmp_path.
    for name in (program, "newmark.idp"):
        shutil.copyfile(EDP / name, tmp_path / name)
    out = run(tmp_path / program, timeout=120)
    assert "OK" in out


def test_probe_key_follows_arguments_and_input_file_contents(tmp_path):
    from cemgran.probing import probe_key

    mesh, dmg = tmp_path / "mesh.msh", tmp_path / "damage.txt"
    mesh.write_text("mesh v1")
    dmg.write_text("0 0 0")
    args = {"mesh_file": mesh, "damage_file": dmg, "frequency_MHz": 1.5, "direction": "y"}
    k = probe_key(args, energy_every=0)
    assert probe_key(dict(args), energy_every=0) == k             # deterministic
    assert probe_key({**args, "frequency_MHz": 0.15}, energy_every=0) != k
    assert probe_key(args, energy_every=5) != k
    dmg.write_text("0 0.1 0")                                     # a re-run loading state
    assert probe_key(args, energy_every=0) != k
    assert probe_key({**args, "damage_file": None}, energy_every=0) != k


def test_probe_key_follows_the_wave_libraries_and_not_the_loading_ones(tmp_path, monkeypatch):
    import cemgran.freefem as ff
    import cemgran.probing as pr
    from cemgran.freefem import included_libraries

    libs = included_libraries((ff.TEMPLATE_DIR / "wave.edp.j2").read_text())
    assert "newmark.idp" in libs and "wave_io.idp" in libs
    assert "mechanics.idp" not in libs and "contact.idp" not in libs
    edp = tmp_path / "edp"
    shutil.copytree(ff.EDP_DIR, edp)
    monkeypatch.setattr(ff, "EDP_DIR", edp)
    monkeypatch.setattr(pr, "EDP_DIR", edp)
    args = {"mesh_file": None, "damage_file": None, "frequency_MHz": 1.5, "direction": "y"}
    k = pr.probe_key(args)
    with open(edp / "mechanics.idp", "a") as f:        # a change to the loading's library
        f.write("// changed\n")
    assert pr.probe_key(args) == k
    with open(edp / "newmark.idp", "a") as f:          # a change to the wave program's
        f.write("// changed\n")
    assert pr.probe_key(args) != k



# tests/data/folded_cement_corner.msh: 128 triangles cut (trunc, the cut labelled 3) from the
# 1.2 % state of the paper preset (g_min 0.03 mm), where a bond's free surface has folded
# onto a bead at (28.616, 0.651): its corner sits 0.75 um inside the bead's boundary. bamg
# refuses to re-mesh it ("the boundary is crossing"); FreeFEM reads it.
FOLDED = Path(__file__).parent / "data" / "folded_cement_corner.msh"


@needs_freefem
@pytest.mark.freefem
def test_a_state_bamg_cannot_remesh_is_probed_on_its_own_mesh(tmp_path, capsys):
    m = WaveMaterials.from_config(preset("block"))
    res = run_wave(tmp_path / "p", FOLDED, materials=m, frequency_MHz=1.5, nsteps=2,
                   remesh_h=0.05, bond_size_factor=0.3, n_receivers=4)
    s = res.summary
    assert s["wave_mesh_kind"] == 0, "the re-mesh should have failed on crossing boundaries"
    assert s["n_triangles"] == s["n_triangles_state"] == 128
    assert s["n_regions"] == 3
    assert np.isfinite(res.traces).all()
    assert "probed on the state's own mesh" in capsys.readouterr().err
    # the same state, unfolded by moving the corner back out of the bead: re-meshed, graded
    lines = FOLDED.read_text().splitlines()
    nv = int(lines[0].split()[0])
    for i in range(1, nv + 1):
        x, y, lab = lines[i].split()
        if abs(float(x) - 28.61626) < 1e-4 and abs(float(y) - 0.65102) < 1e-4:
            lines[i] = f"{float(x)} {float(y) - 0.005} {lab}"
    (tmp_path / "unfolded.msh").write_text("\n".join(lines) + "\n")
    res = run_wave(tmp_path / "q", tmp_path / "unfolded.msh", materials=m, frequency_MHz=1.5,
                   nsteps=2, remesh_h=0.05, bond_size_factor=0.3, n_receivers=4)
    assert res.summary["wave_mesh_kind"] == 2
    assert res.summary["n_triangles"] > 2 * res.summary["n_triangles_state"]
    assert "WARNING" not in capsys.readouterr().err


@needs_freefem
def test_a_state_written_in_msh22_is_probed_like_its_savemesh_file(tmp_path):
    # A state bamg refuses is saved in MSH 2.2 by the loading (edp/mesh_file.idp): the
    # wave stage reads it with gmshload and gets the same probe as from the savemesh file.
    from meshfiles import savemesh_to_msh22

    from cemgran.probing import mesh_file_format, read_freefem_mesh

    m = WaveMaterials.from_config(preset("block"))
    msh22 = tmp_path / "folded22.msh"
    savemesh_to_msh22(FOLDED, msh22)
    assert mesh_file_format(msh22) == "gmsh" and mesh_file_format(FOLDED) == "freefem"
    kw = dict(materials=m, frequency_MHz=1.5, nsteps=3, remesh_h=0.05, bond_size_factor=0.3,
              n_receivers=4, snapshot_steps=(2,))
    a = run_wave(tmp_path / "a", FOLDED, **kw)
    b = run_wave(tmp_path / "b", msh22, **kw)
    assert a.summary["wave_mesh_kind"] == b.summary["wave_mesh_kind"] == 0
    np.testing.assert_array_equal(b.traces, a.traces)
    # the field itself (the pulse has not reached the receivers in 3 steps)
    snap_a, snap_b = (np.loadtxt(d / "snap_0.txt", skiprows=1) for d in (tmp_path / "a",
                                                                          tmp_path / "b"))
    assert abs(snap_a).max() > 0
    np.testing.assert_allclose(snap_b, snap_a, rtol=1e-9, atol=1e-12 * abs(snap_a).max())
    xy, tri, reg = read_freefem_mesh(tmp_path / "b" / "wave_mesh.msh")
    assert tri.shape == (128, 3) and len(np.unique(reg)) == 3


def crush_one_triangle(src: Path, dst: Path, gap: float) -> float:
    """Move an interior vertex of a savemesh file to ``gap`` of the mid-point of the opposite
    edge of one of its interior triangles (the star stays valid: its link is convex);
    returns the crushed triangle's inradius, mm."""
    xy, tri, _ = read_freefem_mesh(src)
    lines = src.read_text().splitlines()
    nv = len(xy)
    boundary = {int(v) - 1 for ln in lines[1 + nv + len(tri):] if ln.split()
                for v in ln.split()[:2]}
    # an edge along no axis: bamg's integer coordinates must still see the triangle turn
    c, a, b = next((t[j], t[(j + 1) % 3], t[(j + 2) % 3]) for t in tri for j in range(3)
                   if not boundary.intersection(t)
                   and np.all(xy[t[(j + 1) % 3]] != xy[t[(j + 2) % 3]]))
    mid = 0.5 * (xy[a] + xy[b])
    normal = np.array([-(xy[b] - xy[a])[1], (xy[b] - xy[a])[0]])
    normal *= np.sign(normal @ (xy[c] - mid)) / np.linalg.norm(normal)
    new = mid + gap * normal
    lab = lines[1 + c].split()[2]
    lines[1 + c] = f"{new[0]:.17g} {new[1]:.17g} {lab}"
    dst.write_text("\n".join(lines) + "\n")
    pa, pb = xy[a], xy[b]
    perimeter = np.linalg.norm(pb - pa) + np.linalg.norm(new - pa) + np.linalg.norm(new - pb)
    area = 0.5 * abs((pb - pa)[0] * (new - pa)[1] - (pb - pa)[1] * (new - pa)[0])
    return 2 * area / perimeter


@needs_freefem
def test_a_state_with_a_crushed_triangle_is_probed_as_read(tmp_path, capsys):
    # FreeFEM 4.9's trunc asserts on a triangle of inradius below ~4e-9 of the mesh extent
    # (paper-x's 1.2 % state: a cement triangle 2 nm across). The probe takes the mesh as
    # read, says so, and runs; an intact mesh still goes through trunc.
    m = WaveMaterials.from_config(preset("block"))
    src = freefem_mesh(tmp_path, "strip", "mesh Th = square(4, 10, [0.4*x, y]);\n"
                                          "Th = change(Th, fregion = 100001);")
    kw = dict(materials=m, frequency_MHz=1.5, nsteps=4, n_receivers=4)
    r = crush_one_triangle(src, tmp_path / "crushed.msh", gap=4e-9)
    assert 1e-9 < r < 3e-9
    res = run_wave(tmp_path / "c", tmp_path / "crushed.msh", **kw)
    s = res.summary
    assert s["state_truncated"] == 0
    assert s["state_min_inradius_mm"] == pytest.approx(r, rel=1e-3)
    assert s["n_triangles"] == s["n_triangles_state"] == 80
    assert np.isfinite(res.traces).all() and abs(res.traces).max() > 0
    assert "nm across" in capsys.readouterr().err
    ok = run_wave(tmp_path / "o", src, **kw)
    assert ok.summary["state_truncated"] == 1
    assert ok.summary["state_min_inradius_mm"] > 1e-3
    assert "WARNING" not in capsys.readouterr().err


def test_state_mesh_notice_only_when_trunc_was_skipped():
    assert state_mesh_notice({"state_truncated": 1, "state_min_inradius_mm": 0.01}) is None
    assert state_mesh_notice({}) is None                          # older probes
    assert "2 nm" in state_mesh_notice({"state_truncated": 0, "state_min_inradius_mm": 2e-6})


def test_wave_mesh_notice_names_the_fallback():
    assert wave_mesh_notice({"wave_mesh_kind": 2}, 0.08, 0.3) is None
    assert wave_mesh_notice({"wave_mesh_kind": 1}, 0.08, 1.0) is None
    assert wave_mesh_notice({"wave_mesh_kind": 0}, 0.0, 1.0) is None       # no re-mesh asked
    assert "uniform re-mesh" in wave_mesh_notice({"wave_mesh_kind": 1}, 0.08, 0.3)
    assert "own mesh" in wave_mesh_notice({"wave_mesh_kind": 0}, 0.08, 1.0)
