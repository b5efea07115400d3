"""Wave probing as a stage: run directory in, ``probe.h5`` out (block preset).

The loading states are emulated as the loading stage stores them: a FreeFEM ``savemesh``
of the loading mesh compressed as the loading's moving wall leaves it (the top wall at
height (1 - strain) H) and the P1dc damage ``d[]`` written with ``<<``.
"""

from __future__ import annotations

import math
import shutil

import h5py
import numpy as np
import pytest

from cemgran.config import preset, with_value
from cemgran.freefem import EDP_DIR, run
from cemgran.probing import (
    WaveMaterials,
    bead_gathers,
    probe_all,
    probe_stage,
    read_probe,
    render_program,
    summed_trace,
)

needs_freefem = pytest.mark.skipif(shutil.which("FreeFem++") is None, reason="no FreeFem++")
pytestmark = [needs_freefem, pytest.mark.freefem]


def first_peak(t, s, f):
    """First peak above half the maximum, windowed parabola (±1/8 period), µs."""
    i = int(np.argmax(s > 0.5 * s.max()))
    while i + 1 < len(s) and s[i + 1] >= s[i]:
        i += 1
    tc = t[i]
    for _ in range(3):
        m = np.abs(t - tc) <= 0.125 / f
        p = np.polyfit(t[m] - tc, s[m], 2)
        tc -= p[1] / (2 * p[0])
    return tc


def velocity(path) -> float:
    pr = read_probe(path)
    f = pr["attrs"]["frequency_MHz"]
    s = summed_trace(pr["traces"], pr["receiver_region"])
    tof = first_peak(pr["time"], s, f) - first_peak(pr["time"], pr["source"], f)
    return pr["attrs"]["thickness_mm"] / tof


def make_state(run_dir, name: str, damage: str, strain: float, more: str = "") -> None:
    """A loading state: savemesh of mesh/loading.msh compressed uniformly along y by
    ``strain`` (then changed by the FreeFEM statements ``more``) and a P1dc damage
    expression on it."""
    d = run_dir / "loading" / "states" / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "make.edp").write_text(
        f'load "gmsh"\ninclude "{EDP_DIR / "mesh_file.idp"}"\n'
        'mesh Th = square(1, 1);\nReadMeshAnyFormat(Th, "../../../mesh/loading.msh")\n'
        f'Th = movemesh(Th, [x, y * (1 - {strain!r})]);\n{more}\n'
        'savemesh(Th, "mesh.msh");\nfespace Dh(Th, P1dc);\n'
        f'Dh d = {damage};\n{{ ofstream f("damage.txt"); f << d[]; }}\n')
    run(d / "make.edp")


@pytest.fixture(scope="module")
def block_run(tmp_path_factory):
    from cemgran.meshing import mesh_stage

    cfg = with_value(preset("block"), "probe.n_receivers", 50)
    out = tmp_path_factory.mktemp("block")
    mesh_stage(cfg, out)
    make_state(out, "e0.0300", "0.36", 0.03)
    return cfg, out


def test_probe_file_layout_and_attributes(block_run):
    cfg, out = block_run
    events = []
    path = probe_stage(cfg, out, "initial", 1.5, "y", progress=events.append,
                       snapshots_us=(0.3, 0.6))
    assert path == out / "probes" / "initial-1.5-y" / "probe.h5"
    with h5py.File(path) as h:
        nt = len(h["time"])
        assert h["traces"].shape == (50, nt)
        assert h["source"].shape == (nt,)
        assert h["receiver_position"].shape == h["receiver_bead"].shape == (50,)
        a = h.attrs
        assert a["frequency_MHz"] == 1.5 and a["direction"] == "y" and a["state"] == "initial"
        assert a["strain"] == 0 and a["thickness_mm"] == pytest.approx(1.0)
        assert "config_toml" in a and "program_sha256" in a and "git_revision" in a
        assert a["fem_factor_s"] >= 0 and a["fem_ndof"] > 1000
        t = h["time"][()]
        # automatic dt = 1/(40 f), duration = 3 transits at the bond speed plus the pulse
        assert t[1] - t[0] == pytest.approx(1 / 60, rel=1e-9)
        c = WaveMaterials.from_config(cfg).cp_bond
        assert t[-1] == pytest.approx(3 / c + 1 / 1.5, abs=1 / 60)
        pos = h["receiver_position"][()]
        assert pos[0] == pytest.approx(1 / 50) and pos[-1] == pytest.approx(2 - 1 / 50)
        # the block is one bond region: no bead under any receiver
        assert np.all(h["receiver_bead"][()] == -1)
        assert len(h["snapshots"]) == 2
    steps = [e for e in events if "step" in e]
    assert steps and steps[-1]["step"] == steps[-1]["nt"] == str(nt - 1)
    assert all(e["state"] == "initial" and e["direction"] == "y" for e in steps)
    assert (path.parent / "wave.edp").is_file() and (path.parent / "wave_mesh.msh").is_file()


def test_a_finished_probe_is_kept_and_a_changed_one_rerun(block_run):
    cfg, out = block_run
    events = []
    path = probe_stage(cfg, out, "initial", 1.5, "y", snapshots_us=(0.3,), tag="-keep")
    stamp = path.stat().st_mtime_ns
    again = probe_stage(cfg, out, "initial", 1.5, "y", progress=events.append,
                        snapshots_us=(0.3,), tag="-keep")
    assert again == path and path.stat().st_mtime_ns == stamp   # not recomputed
    assert events == []
    # a changed argument (here the pulse amplitude) re-runs it
    louder = with_value(cfg, "probe.amplitude_MPa", 2.0)
    probe_stage(louder, out, "initial", 1.5, "y", snapshots_us=(0.3,), tag="-keep")
    assert path.stat().st_mtime_ns != stamp
    with h5py.File(path) as h:
        assert np.abs(h["source"][()]).max() == pytest.approx(2.0, rel=1e-6)


def test_damaged_state_is_remeshed_and_slower(block_run):
    cfg, out = block_run
    v0 = velocity(probe_stage(cfg, out, "initial", 1.5, "x", mesh_source="loading",
                              tag="-remeshed"))
    p = probe_stage(cfg, out, "e0.0300", 1.5, "x", mesh_source="loading", tag="-remeshed")
    a = read_probe(p)["attrs"]
    assert a["strain"] == pytest.approx(0.03)
    # adaptmesh re-meshed the (coarse) loading mesh uniformly at mesh.h_wave
    assert a["fem_n_triangles"] > 2 * a["fem_n_triangles_state"]
    assert a["fem_damage_integral_mm2"] == pytest.approx(0.36 * 2.0 * 0.97, rel=1e-6)
    assert velocity(p) / v0 == pytest.approx(math.sqrt(1 - 0.36), rel=0.005)


def test_a_thin_damaged_band_delays_the_wave_as_layers_in_series(block_run):
    # A band of d = 0.5, 50 um thick (the wave re-mesh's size) across the whole width, on
    # the loading mesh split 8 times (12.5 um). Normal to a wave 28 times longer it is a
    # layer in series: 1/M = (1 - phi)/M0 + phi/((1 - d) M0), phi its share of the
    # thickness, so V/V0 = (1 - phi + phi/(1 - d))^(-1/2) = 0.9759. On the state's own
    # mesh (the default source) the probe gives 0.9782. Re-meshed at h_wave, with its
    # damage interpolated, the same state keeps its damage integral (0.0512 against
    # 0.05 mm2) but loses a third of the delay (0.9842): the band is smeared.
    cfg, out = block_run
    split = "Th = trunc(Th, 1, split=8);"
    band, d, strain = 0.05, 0.5, 0.001
    mid = 0.5 * (1 - strain)
    make_state(out, "e0.0005", "0.", 0.0005, more=split)
    make_state(out, "e0.0010", f"(abs(y - {mid}) < {band / 2}) ? {d} : 0.", strain, more=split)
    v0 = velocity(probe_stage(cfg, out, "e0.0005", 1.5, "y"))
    p = probe_stage(cfg, out, "e0.0010", 1.5, "y")
    a = read_probe(p)["attrs"]
    assert a["fem_wave_mesh_kind"] == 0 and a["mesh_source"] == "state"
    assert a["fem_n_triangles"] == a["fem_n_triangles_state"]       # the mesh as stored
    assert a["fem_damage_integral_mm2"] == pytest.approx(d * band * 2.0, rel=0.02)
    phi = band / (1 - strain)
    expected = (1 - phi + phi / (1 - d)) ** -0.5
    assert velocity(p) / v0 == pytest.approx(expected, abs=0.003)
    remeshed = probe_stage(cfg, out, "e0.0010", 1.5, "y", mesh_source="loading", tag="-r")
    ar = read_probe(remeshed)["attrs"]
    assert ar["fem_damage_integral_mm2"] == pytest.approx(d * band * 2.0, rel=0.05)
    assert 1 - velocity(remeshed) / v0 < 0.8 * (1 - velocity(p) / v0)


def test_remeshing_bias_on_the_undeformed_block(block_run):
    # wave.msh (gmsh, uniform) vs adaptmesh of loading.msh: same sample, same speed.
    cfg, out = block_run
    v_wave = velocity(probe_stage(cfg, out, "initial", 1.5, "y", mesh_source="wave",
                                  tag="-wavemesh"))
    v_adapt = velocity(probe_stage(cfg, out, "initial", 1.5, "y", mesh_source="loading",
                                   tag="-loadingmesh"))
    assert v_adapt == pytest.approx(v_wave, rel=0.003)


def test_probe_all_runs_side_by_side(block_run):
    cfg, out = block_run
    cfg = with_value(cfg, "probe.directions", ("y", "x"))
    cfg = with_value(cfg, "probe.states", ("initial", "e0.0300"))
    done = []
    paths = probe_all(cfg, out, jobs=2, progress=done.append)
    assert [p.parent.name for p in paths] == ["initial-1.5-y", "initial-1.5-x",
                                              "e0.0300-1.5-y", "e0.0300-1.5-x"]
    assert all(p.is_file() for p in paths) and len(done) == 4
    vy, vx = velocity(paths[0]), velocity(paths[1])
    assert vy == pytest.approx(vx, rel=0.005)     # an isotropic block


def test_render_program_runs_by_hand(block_run, tmp_path):
    cfg, out = block_run
    prog, sha = render_program(cfg, out, "e0.0300", 1.5, "y", out=tmp_path / "w" / "wave.edp")
    assert len(sha) == 64
    text = prog.read_text()
    assert "adaptmesh" in text and "state_damage.txt" in text
    run(prog)                                   # self-contained: inputs copied beside it
    assert (prog.parent / "traces.txt").is_file()


def test_bad_state_names_the_producer(block_run):
    cfg, out = block_run
    with pytest.raises(FileNotFoundError, match="cemgran load"):
        probe_stage(cfg, out, "e0.0600", 1.5, "y")


def test_figures(block_run, tmp_path):
    from cemgran.figures import save_figure
    from cemgran.figures.probing import plot_gather, plot_receiver_states, plot_snapshots

    cfg, out = block_run
    p0 = probe_stage(cfg, out, "initial", 1.5, "y", snapshots_us=(0.4,))
    p1 = probe_stage(cfg, out, "e0.0300", 1.5, "y", snapshots_us=(0.4,))
    for name, fig in (("f9", plot_snapshots([[p0, p1]], time_us=0.4)),
                      ("f10", plot_gather(p0)), ("f11", plot_receiver_states([p0, p1]))):
        f = save_figure(fig, tmp_path / f"{name}.png")
        assert f.is_file() and f.stat().st_size > 10_000


def test_bead_gathers_and_sum():
    bead = np.array([-1, 3, 3, -1, 0, 0, 0, -1])
    g = bead_gathers(bead)
    assert list(g) == [3, 0] and g[0].tolist() == [4, 5, 6]
    tr = np.arange(16.0).reshape(8, 2)
    region = np.array([0, 4, 4, 0, 1, 1, 1, 100001])
    assert summed_trace(tr, region).tolist() == tr[region > 0].sum(0).tolist()


def test_a_state_on_a_coarser_wave_mesh_gets_the_initial_state_on_that_mesh(block_run):
    from cemgran.probing import reference_label, reference_tasks

    cfg, out = block_run
    cfg = with_value(cfg, "probe.directions", ("x",))
    cfg = with_value(cfg, "probe.states", ("initial", "e0.0300"))
    cfg = with_value(cfg, "probe.mesh_source", "loading")
    first = probe_all(cfg, out)
    assert len(first) == 2 and reference_tasks(first) == []     # the same kind: no reference
    initial_kind = read_probe(first[0])["attrs"]["fem_wave_mesh_kind"]
    assert initial_kind > 0
    # as when bamg refuses to re-mesh a folded state: probed on its own loading mesh
    with h5py.File(first[1], "r+") as h:
        h.attrs["fem_wave_mesh_kind"] = 0
    assert reference_tasks(first) == [(1.5, "x", 0)]
    paths = probe_all(cfg, out)
    assert paths[:2] == first and len(paths) == 3
    ref = paths[2]
    assert ref.parent.name == "initial-1.5-x-ref-state" and reference_label(ref) == "state"
    a = read_probe(ref)["attrs"]
    assert a["state"] == "initial" and a["fem_wave_mesh_kind"] == 0
    assert a["fem_n_triangles"] == a["fem_n_triangles_state"]      # the mesh as it is
    # the undamaged block on its coarse loading mesh: the same speed, to the mesh's error
    assert velocity(ref) == pytest.approx(velocity(first[0]), rel=0.01)
    assert reference_tasks(paths) == [(1.5, "x", 0)]     # the reference is not a state


def test_a_reference_that_fails_is_left_out_with_a_warning(block_run, monkeypatch, capsys):
    from cemgran import probing

    cfg, out = block_run
    cfg = with_value(cfg, "probe.directions", ("x",))
    cfg = with_value(cfg, "probe.states", ("initial", "e0.0300"))
    cfg = with_value(cfg, "probe.mesh_source", "loading")
    paths = probe_all(cfg, out)
    with h5py.File(paths[1], "r+") as h:
        h.attrs["fem_wave_mesh_kind"] = 1     # as if probed on the uniform fallback
    stale = out / "probes" / "initial-1.5-x-ref-uniform" / "probe.h5"

    def refused(cfg, out_dir, f, d, kind, progress=None):
        stale.parent.mkdir(parents=True, exist_ok=True)
        stale.write_text("half written")
        raise RuntimeError("bamg refused the initial state too")

    monkeypatch.setattr(probing, "reference_probe", refused)
    capsys.readouterr()
    again = probe_all(cfg, out)
    assert [p.parent.name for p in again] == ["initial-1.5-x", "e0.0300-1.5-x"]
    assert not stale.exists()
    assert "no reference for a uniform re-mesh at 1.5 MHz along x" in capsys.readouterr().err


# One bottom vertex of the state (the one nearest x = 1) pushed 0.5 µm past the bottom
# wall, its two edges free surface: a wall contact as the loading's penalty leaves it.
PUSH_ONE_BOTTOM_VERTEX = """
int iv = -1;
for (int i = 0; i < Th.nv; i++)
    if (abs(Th(i).y) < 1e-12 && (iv < 0 || abs(Th(i).x - 1) < abs(Th(iv).x - 1))) iv = i;
real[int] mids(2);
int nm = 0;
for (int k = 0; k < Th.nbe; k++)
    if (Th.be(k)[0] == iv || Th.be(k)[1] == iv)
        mids[nm++] = 0.5 * (Th(Th.be(k)[0]).x + Th(Th.be(k)[1]).x);
Th = change(Th, flabel = (label == 1 && (abs(x - mids[0]) < 1e-9 || abs(x - mids[1]) < 1e-9))
                         ? 6 : label);
fespace P1h(Th, P1);
P1h push = 0;
push[][iv] = -5e-4;
Th = movemesh(Th, [x, y + push]);
"""


def test_a_state_past_the_receiving_wall_is_probed_like_the_undisturbed_one(block_run):
    # The state: a node 0.5 µm past the receiving wall made the mesh's lowest y
    # -0.5 µm. The stage finds the wall planes from the state's strain, not from that.
    cfg, out = block_run
    make_state(out, "e0.0100", "0", 0.01)
    ref = probe_stage(cfg, out, "e0.0100", 1.5, "y", tag="-undisturbed")
    make_state(out, "e0.0100", "0", 0.01, more=PUSH_ONE_BOTTOM_VERTEX)
    path = probe_stage(cfg, out, "e0.0100", 1.5, "y")
    pr = read_probe(path)
    a = pr["attrs"]
    assert a["fem_contact_edges_bottom"] == 2
    assert a["fem_material_gap_bottom_mm"] == pytest.approx(-5e-4, rel=1e-9)
    assert a["fem_wall_y0"] == 0 and a["fem_wall_y1"] == pytest.approx(0.99, rel=1e-12)
    assert a["thickness_mm"] == pytest.approx(0.99, rel=1e-12)
    assert np.all(pr["receiver_region"] == 100001)
    assert pr["receiver_offset"].min() < -2.5e-4
    # a node moved by 0.5 µm moves the arrival by at most 0.5 µm / c: 0.05 % of the transit
    assert velocity(path) == pytest.approx(velocity(ref), rel=5e-4)


def test_a_probe_that_records_nothing_is_an_error(block_run):
    # The sample lifted 5 µm off the receiving wall, its bottom now free surface: nothing
    # touches that wall, and the probe is an error, not a velocity.
    from cemgran.probing import NoSignalError

    cfg, out = block_run
    lift = "Th = movemesh(Th, [x, 0.005 + y * (1 - 0.005 / 0.995)]);\n" \
           "int[int] free = [1, 6];\nTh = change(Th, label = free);"
    make_state(out, "e0.0050", "0", 0.005, more=lift)
    with pytest.raises(NoSignalError, match=r"state e0\.0050 at 1\.5 MHz along y: none of the "
                                            r"50 receivers .*bottom wall \(y = 0 mm\).*0\.005 mm"):
        probe_stage(cfg, out, "e0.0050", 1.5, "y")
    assert not (out / "probes" / "e0.0050-1.5-y" / "probe.h5").exists()


def test_a_state_whose_flats_are_off_its_walls_is_refused(block_run):
    # A mesh compressed by 1 % stored as the 2 % state: its top flat lies 0.01 mm above
    # the piston's plane, and wall contacts found against that plane would be wrong.
    cfg, out = block_run
    make_state(out, "e0.0200", "0", 0.01)
    with pytest.raises(ValueError, match=r"state e0\.0200: a wall flat lies 0\.01 mm"):
        probe_stage(cfg, out, "e0.0200", 1.5, "y")


def test_state_walls_take_the_strain_the_loading_wrote(tmp_path):
    from cemgran.probing import WallPlanes, state_walls

    cfg = preset("paper")
    assert state_walls(cfg, tmp_path, "initial") == WallPlanes(0.0, 30.0, 0.0, 10.0)
    d = tmp_path / "loading" / "states" / "e0.0051"
    d.mkdir(parents=True)
    assert state_walls(cfg, tmp_path, "e0.0051").top == pytest.approx(10 * (1 - 0.0051))
    # the strain of the step the loading stored the state at, not the state's name
    (d / "fields.txt").write_text("strain 0.0051234567890123456 d_int 0\n")
    assert state_walls(cfg, tmp_path, "e0.0051").top == 10 * (1 - 0.0051234567890123456)
    x = with_value(cfg, "loading.axis", "x")
    assert state_walls(x, tmp_path, "e0.0051") == WallPlanes(0.0, 30 * (1 - 0.0051234567890123456),
                                                             0.0, 10.0)
