"""The loading stage end to end: block preset against the analytic oedometer, resume
after kill -9, and the reaction of one bond between two beads under mesh refinement."""

import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from meshfiles import msh22_to_savemesh
from processes import freefem_pids_under

from cemgran.config import preset, validate, with_value
from cemgran.loading import (
    latest_checkpoint,
    load_stage,
    oedometer_analytic,
    read_curve,
    state_steps,
    states_kept_on_resume,
)
from cemgran.probing import mesh_file_format, read_freefem_mesh
from cemgran.store import macro_stress

pytestmark = pytest.mark.freefem
if shutil.which("FreeFem++") is None:
    pytest.skip("FreeFem++ is not installed", allow_module_level=True)


def block_cfg(**over):
    cfg = preset("block")
    for k, v in {"loading.checkpoint_every": 5, **over}.items():
        cfg = with_value(cfg, k, v)
    return validate(cfg)


def mesh_block(cfg, d):
    from cemgran.meshing import mesh_stage

    mesh_stage(cfg, d)


@pytest.fixture(scope="module")
def block_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("block")
    cfg = block_cfg()
    mesh_block(cfg, d)
    lines = []
    path = load_stage(cfg, d, progress=lines.append)
    return cfg, d, path, lines


def test_block_follows_the_analytic_oedometer(block_run):
    cfg, d, path, lines = block_run
    b = cfg.bonds
    with h5py.File(path) as f:
        e = f["curve/strain"][:]
        s = macro_stress(f)
        m0 = f.attrs["M0_GPa"] * 1e3
        first_pl = f.attrs["strain_first_plastic"]
        assert set(f["states"]) == {"initial", "e0.0300", "e0.0600"}
        st = f["states/e0.0600"]
        assert st["stress"].shape == (len(st["triangles"]), 3, 4)
        assert st.attrs["height_mm"] == pytest.approx(cfg.cell.height * (1 - 0.06), rel=1e-9)
        assert st["bond_damage"].shape == (1,)
        np.testing.assert_array_equal(np.unique(st["region"][:]), [100001])
    r = oedometer_analytic(e, b.lame_lambda, b.lame_mu, b.yield_MPa)
    assert m0 == pytest.approx(b.M, rel=5e-3)
    np.testing.assert_allclose(s, r["stress"], rtol=1e-3, atol=1e-9)
    inc = cfg.loading.final_strain / cfg.loading.n_steps
    assert r["strain_yield"] <= first_pl < r["strain_yield"] + inc
    assert len(lines) == cfg.loading.n_steps and "d_ave" in lines[-1]
    # the wave stage's inputs
    for name in ("initial", "e0.0300", "e0.0600"):
        sd = d / "loading" / "states" / name
        assert (sd / "mesh.msh").is_file()
        text = (sd / "damage.txt").read_text().split()
        _, tri, _ = read_freefem_mesh(sd / "mesh.msh")
        assert mesh_file_format(sd / "mesh.msh") == "gmsh"
        assert int(text[0]) == 3 * len(tri)
        assert (sd / "state.vtu").is_file()


def test_resume_after_kill_gives_the_same_curve(block_run, tmp_path):
    cfg, d0, path0, _ = block_run
    d = tmp_path / "run"
    mesh_block(cfg, d)
    code = ("import sys; from cemgran.config import preset, with_value, validate;"
            "from cemgran.loading import load_stage;"
            "cfg = preset('block');"
            "cfg = validate(with_value(cfg, 'loading.checkpoint_every', 5));"
            f"load_stage(cfg, {str(d)!r})")
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    target = d / "loading" / "ckpt" / "step_25" / "state.txt"
    t0 = time.monotonic()
    while not target.is_file() and time.monotonic() - t0 < 120 and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert target.is_file(), "the run did not reach its step-25 checkpoint"
    assert not (d / "loading.h5").exists()
    # what the pipeline probes beside the resumed loading: the states up to its checkpoint
    ck = latest_checkpoint(d / "loading")
    kept = states_kept_on_resume(cfg, d)
    assert kept == [n for step, n, _ in state_steps(cfg) if step <= ck]
    assert "initial" in kept and "e0.0600" not in kept
    path = load_stage(cfg, d, resume=True)
    with h5py.File(path) as f, h5py.File(path0) as g:
        assert f.attrs["resumed_from_step"] >= 25
        np.testing.assert_allclose(f["curve/stress"][:], g["curve/stress"][:], rtol=1e-13)
        np.testing.assert_allclose(f["states/e0.0600/eps_p"][:], g["states/e0.0600/eps_p"][:],
                                   rtol=1e-10, atol=1e-14)


def test_a_loading_program_killed_keeps_what_it_reached_and_resumes(block_run, tmp_path):
    """FreeFEM killed by signal 9 (what the kernel's out-of-memory killer sends) while the
    loading runs: the stage ends as a stop, ``loading.h5`` holds the curve and states
    reached and says how to go on, and a resume ends where the uninterrupted run did."""
    import threading

    from cemgran.loading import LoadingIncomplete

    cfg, d0, path0, _ = block_run
    d = tmp_path / "run"
    mesh_block(cfg, d)
    raised: list[BaseException] = []

    def load():
        try:
            load_stage(cfg, d)
        except BaseException as exc:  # noqa: BLE001 - handed to the test's thread
            raised.append(exc)

    worker = threading.Thread(target=load)
    worker.start()
    target = d / "loading" / "ckpt" / "step_25" / "state.txt"
    t0 = time.monotonic()
    while not target.is_file() and time.monotonic() - t0 < 120 and worker.is_alive():
        time.sleep(0.05)
    pids = freefem_pids_under(d / "loading")
    assert len(pids) == 1, f"not one loading program to kill: {pids}"
    os.kill(pids[0], signal.SIGKILL)
    worker.join(60)
    assert len(raised) == 1 and isinstance(raised[0], LoadingIncomplete), raised
    exc = raised[0]
    assert exc.resumable and 0.025 <= exc.strain < cfg.loading.final_strain
    assert "killed (signal 9" in exc.reason and "checkpoint of step" in exc.reason
    with h5py.File(d / "loading.h5") as f:
        assert f.attrs["completed"] == 0 and f.attrs["resumable"] == 1
        assert f.attrs["stopped_at_strain"] == pytest.approx(exc.strain)
        assert "initial" in f["states"] and "e0.0600" not in f["states"]
        assert len(f["curve/step"]) >= 25
        # no counts printed: those of the checkpoint the resume goes on from, no more than
        # the uninterrupted run's
        with h5py.File(path0) as g:
            for key in ("program_eroded", "program_remeshes", "program_factorisations"):
                assert 0 <= f.attrs[key] <= g.attrs[key], key
    path = load_stage(cfg, d, resume=True)
    with h5py.File(path) as f, h5py.File(path0) as g:
        assert f.attrs["completed"] == 1 and f.attrs["resumed_from_step"] >= 25
        np.testing.assert_allclose(f["curve/stress"][:], g["curve/stress"][:], rtol=1e-13)


def test_resume_from_an_older_runs_savemesh_checkpoint_gives_the_same_curve(block_run, tmp_path):
    # The program writes every mesh in MSH 2.2 (edp/mesh_file.idp); an older run's
    # checkpoints hold savemesh files. A resume must read those too and end where the
    # uninterrupted run did.
    cfg, d0, path0, _ = block_run
    d = tmp_path / "run"
    mesh_block(cfg, d)
    load_stage(cfg, d)      # (the rendered program names its directory: run it in d)
    (d / "loading.h5").unlink()
    for ck in (d / "loading" / "ckpt").glob("step_*"):
        if ck.name != "step_30":
            shutil.rmtree(ck)
    msh = d / "loading" / "ckpt" / "step_30" / "mesh.msh"
    assert mesh_file_format(msh) == "gmsh"
    msh22_to_savemesh(msh, msh)
    assert mesh_file_format(msh) == "freefem"
    path = load_stage(cfg, d, resume=True)
    with h5py.File(path) as f, h5py.File(path0) as g:
        assert f.attrs["resumed_from_step"] == 30
        np.testing.assert_allclose(f["curve/stress"][:], g["curve/stress"][:], rtol=1e-10)
        np.testing.assert_allclose(f["states/e0.0600/eps_p"][:], g["states/e0.0600/eps_p"][:],
                                   rtol=1e-10, atol=1e-14)


def test_resume_with_a_changed_program_says_it_starts_over(tmp_path, caplog):
    cfg = block_cfg(**{"loading.final_strain": 0.01, "loading.n_steps": 10,
                       "loading.states": (0.0, 0.01)})
    d = tmp_path / "run"
    mesh_block(cfg, d)
    load_stage(cfg, d)
    assert states_kept_on_resume(cfg, d) == ["initial", "e0.0100"]
    with caplog.at_level(logging.WARNING, logger="cemgran"), \
            h5py.File(load_stage(cfg, d, resume=True, reuse_rate=0.3)) as f:
        assert f.attrs["resumed_from_step"] == 0
    assert any("program changed" in r.getMessage() and r.levelno == logging.WARNING
               for r in caplog.records)
    # its checkpoints are the other program's: a resume of this one would start over
    assert states_kept_on_resume(cfg, d) == []
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cemgran"), \
            h5py.File(load_stage(cfg, d, resume=True, reuse_rate=0.3)) as f:
        assert f.attrs["resumed_from_step"] == 10   # same program: from its last checkpoint
    assert not any("program changed" in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------- two beads


def two_bead_config(W: float, H: float, R: float, cut: float, h_fine: float,
                    final_strain: float, n_steps: int):
    """The ``small`` preset recast for two beads of radius R in a W x H cell."""
    cfg = preset("small")
    for k, v in {"cell.width": W, "cell.height": H, "packing.n_beads": 2,
                 "packing.n_bonds": 1, "packing.r_min": R, "packing.r_max": R,
                 "packing.packing_fraction": 0.6, "packing.wall_cut": cut,
                 "mesh.h_fine": h_fine, "mesh.h_coarse": 0.1, "mesh.grading_distance": 0.2,
                 "mesh.h_wave": 0.1, "loading.final_strain": final_strain,
                 "loading.n_steps": n_steps, "loading.states": (0.0, final_strain),
                 "loading.adapt_every": 0}.items():
        cfg = with_value(cfg, k, v)
    return validate(cfg)


def two_bead_case(d: Path, h_fine: float, **over):
    """One bond between two beads stacked along y, packed and meshed in ``d``; ``over``:
    configuration values set on top. Returns the configuration."""
    from cemgran.meshing import mesh_stage
    from cemgran.packing import Packing, write_packing

    R, cut, gap = 0.5, 0.01, 0.05
    W = 1.2
    x0 = R - cut
    c1 = (x0, R - cut)
    c2 = (x0, c1[1] + 2 * R + gap)
    H = c2[1] + R - cut
    cfg = two_bead_config(W, H, R, cut, h_fine, 0.004, 8)
    for k, v in over.items():
        cfg = with_value(cfg, k, v)
    cfg = validate(cfg)
    cutm = np.array([[True, False, False, True], [False, False, True, True]])
    pk = Packing(center=np.array([c1, c2]), radius=np.array([R, R]), cut=cutm,
                 pair=np.array([[0, 1]]), halfwidth=np.array([0.4 * R]), width=W, height=H,
                 wall_cut=cut, g_min=0.01, lam=0.4, seed=0)
    d.mkdir(parents=True)
    write_packing(pk, d / "packing.h5", cfg)
    mesh_stage(cfg, d)
    return cfg


def two_bead_run(root: Path, h_fine: float) -> float:
    """The two-bead case loaded; returns the wall force F (N/mm)."""
    d = root / f"h{h_fine}"
    cfg = two_bead_case(d, h_fine)
    W = cfg.cell.width
    with h5py.File(load_stage(cfg, d)) as f:
        stress = macro_stress(f)
        n_pl = f["curve/n_plastic_bonds"][:]
    assert n_pl[-1] == 1, "the bond should have yielded"
    return float(stress[-1] * W)


def test_two_bead_reaction_converges_under_refinement(tmp_path):
    forces = [two_bead_run(tmp_path, h) for h in (0.04, 0.02, 0.01)]
    assert all(f > 0 for f in forces)
    assert abs(forces[2] - forces[1]) / forces[2] < 0.02, forces
    # the coarsest mesh is within a few per cent too (measured: 0.3 % steps)
    assert abs(forces[0] - forces[2]) / forces[2] < 0.05, forces


def test_a_stored_state_labels_its_boundary_vertices_and_measures_its_bonds(tmp_path):
    """Each stored vertex carries the smallest label of the boundary edges it ends (walls
    1-4, interfaces 5, free surface 6) and 0 inside, after the mesh has moved; each bond
    its meshed area over its packed one."""
    d = tmp_path / "labels"
    cfg = two_bead_case(d, 0.04)
    with h5py.File(load_stage(cfg, d)) as f:
        last = max(f["states"], key=lambda n: f[f"states/{n}"].attrs["strain"])
        st = f[f"states/{last}"]
        assert st.attrs["strain"] > 0
        xy, lab = st["vertices"][...], st["vertex_label"][...]
        # the bond's meshed area against its packed one: within the meshing's 2 % at the
        # start, and not crushed at 0.4 %
        first = f["states/initial/bond_area_ratio"][...]
        assert first.shape == (1,) and abs(first[0] - 1) < 0.02, first
        assert 0.9 < st["bond_area_ratio"][0] <= first[0] and st.attrs["crushed_bonds"] == 0
        # the contact holds: no free-surface vertex of any state inside another body
        assert all(g.attrs["crossing_vertices"] == 0 for g in f["states"].values())
        # the bond's four junctions with its beads keep their voids at 0.4 %: none folded
        for g in (f["states/initial"], st):
            assert g.attrs["junctions_folded"] == 0
            assert 90 < g.attrs["junction_void_min_deg"] < 180, g.attrs["junction_void_min_deg"]
    assert set(np.unique(lab)) == {0, 1, 3, 4, 5, 6}   # no bead is cut by the right wall
    assert np.abs(xy[lab == 1, 1]).max() < 1e-9                  # bottom wall, held
    assert np.abs(xy[lab == 4, 0]).max() < 1e-9                  # left wall, held
    top = xy[lab == 3, 1]
    assert top.max() - top.min() < 1e-9 and top[0] < cfg.cell.height   # the moved piston
    assert (lab == 0).sum() > (lab > 0).sum()


def test_a_step_no_halving_converges_stops_the_loading_after_max_cuts(tmp_path):
    """A tolerance no iterate reaches (1e-300) on the two-bead case: the increment is
    halved ``max_cuts`` times, each attempt failing, and the loading then stops with the
    program's ERROR line; no step is ever committed out of balance."""
    from cemgran.freefem import FreeFemError

    d = tmp_path / "stop"
    cfg = two_bead_case(d, 0.04, **{"loading.tolerance": 1e-300})
    with pytest.raises(FreeFemError, match=r"ERROR step=1 strain=0 residual=\S+ cuts=3 "
                                           r"region=[12] at=\("):
        load_stage(cfg, d, max_cuts=2)
    log = (d / "loading" / "freefem.log").read_text()
    cuts = re.findall(r"WARNING step 1: no convergence in (\d+) iterations \(residual \S+, "
                      r"best (\S+), largest in region \d+ at \(\S+, \S+\)\), cutting the "
                      r"increment", log)
    # the whole increment and its two halvings, each given its iterations
    assert len(cuts) == 3
    assert all(int(n) >= cfg.loading.max_iterations for n, _ in cuts)
    # each attempt's best iterate balances to round-off, not to the impossible tolerance
    assert all(0 < float(best) < 1e-9 for _, best in cuts)
    assert "committed" not in log
    # no row: the step never completed an increment
    rows = [ln for ln in (d / "loading" / "curve.txt").read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]
    assert rows == []


def squeezed_bond_case(root):
    """Two beads joined at 60 degrees by a 10-um bond, packed and meshed in ``root``."""
    from cemgran.meshing import mesh_stage
    from cemgran.packing import Packing, write_packing

    R, cut, gap = 0.5, 0.01, 0.01
    ang = math.radians(60)
    c1 = (R - cut, R - cut)
    c2 = (c1[0] + (2 * R + gap) * math.cos(ang), c1[1] + (2 * R + gap) * math.sin(ang))
    W, H = c2[0] + R - cut, c2[1] + R - cut
    cfg = two_bead_config(W, H, R, cut, 0.03, 0.03, 30)
    cutm = np.array([[True, False, False, True], [False, True, True, False]])
    pk = Packing(center=np.array([c1, c2]), radius=np.array([R, R]), cut=cutm,
                 pair=np.array([[0, 1]]), halfwidth=np.array([0.2 * R]), width=W, height=H,
                 wall_cut=cut, g_min=gap, lam=0.2, seed=0)
    write_packing(pk, root / "packing.h5", cfg)
    mesh_stage(cfg, root)
    return cfg


def test_a_bond_squeezed_flat_stops_the_loading_cleanly_and_names_the_bond(tmp_path):
    """Without the body-to-body contact and the erosion, the pendular bond's rim is
    squeezed flat (measured: at 2.108 %, in step 22) and neither the ALE motion, a re-mesh
    nor halving helps. The stage must keep what it reached and say where, not crash."""
    from cemgran.loading import LoadingIncomplete

    cfg = with_value(squeezed_bond_case(tmp_path), "loading.erosion_max_fraction", 0.0)
    with pytest.raises(LoadingIncomplete) as info:
        load_stage(cfg, tmp_path, body_contact=False)
    stop = info.value
    assert 0.015 < stop.strain < 0.025
    assert "distorted mesh region=100001" in stop.reason
    assert "bond 0, between beads 0 and 1, initial gap 10.0 µm" in stop.reason
    # each halving of the distorted increment is in the log (progress while it halves)
    log = (tmp_path / "loading" / "freefem.log").read_text()
    assert log.count("halving the increment") >= 3
    with h5py.File(stop.path) as f:
        assert f.attrs["completed"] == 0
        assert f["curve/strain"][-1] == pytest.approx(stop.strain)
        assert np.isfinite(f["curve/body_contacts"][:]).all()
        assert (f["curve/body_contacts"][:] == 0).all()
        assert f.attrs["contact_body_pairs"] == 0 and f["contact/bodies"].shape == (0, 2)
        # the state it stopped in is kept as a state to probe, at the strain the ERROR
        # line gives (the step's increments committed before the stop included)
        name = f.attrs["stop_state"]
        error = re.search(r"ERROR step=(\d+) strain=(\S+)", log)
        error_strain = float(error.group(2))
        assert name == f"e{error_strain:.4f}-stop"
        assert f[f"states/{name}"].attrs["stop"] == 1
        assert f[f"states/{name}"].attrs["strain"] == pytest.approx(error_strain, rel=1e-5)
        assert f["curve/strain"][-1] == pytest.approx(error_strain, rel=1e-5)
    # the stop came part way through its step; that partial step has its row, at the
    # state's strain, once (the ERROR line adds no second one)
    curve = read_curve(tmp_path / "loading" / "curve.txt")
    assert int(curve["step"][-1]) == int(error.group(1))
    assert curve["strain"][-2] < error_strain < curve["strain"][-2] + 0.001
    from cemgran.probing import stored_states

    assert name in stored_states(tmp_path)
    assert not (tmp_path / "loading" / "stop_state").exists()


def test_a_stop_on_the_residual_names_the_plastic_bond_where_it_is_largest(tmp_path):
    """Two Newton iterations an increment: the elastic steps converge in one, the first
    plastic one cannot, so the loading stops there. The residual left is the plastic
    bond's (the beads are linear), and the stop must say so: the bond, its beads, its
    state at the stop, and a position on the bond."""
    from cemgran.loading import LoadingIncomplete

    cfg = with_value(squeezed_bond_case(tmp_path), "loading.max_iterations", 2)
    with pytest.raises(LoadingIncomplete) as info:
        load_stage(cfg, tmp_path, max_cuts=2)
    stop = info.value
    assert "the residual is largest in bond 0, between beads 0 and 1, initial gap 10.0 µm" \
        in stop.reason
    assert re.search(r"at the stop its cement covers \d+ % of its packed area, εp reaches "
                     r"\S+ and d \S+\]", stop.reason)
    at = re.search(r"cuts=3 region=100001 at=\((\S+),(\S+)\)", stop.reason)
    # on the bond: within its half-width (0.1 mm) of the midpoint of the beads' centres
    with h5py.File(tmp_path / "packing.h5") as f:
        mid = f["beads/center"][...].mean(axis=0)
    assert np.hypot(float(at.group(1)) - mid[0], float(at.group(2)) - mid[1]) < 0.12
    log = (tmp_path / "loading" / "freefem.log").read_text()
    assert re.search(r"largest in region 100001 at \(", log)


def test_erosion_removes_the_crushed_cement_where_the_bond_is_squeezed_flat(tmp_path):
    """The same case with the erosion of crushed cement (capped at 5 % of the bond here:
    the cell has a single thin bond): where every halving inverts the squeezed rim, those
    triangles are removed and the state balanced (measured: 6 triangles, 1.3e-5 mm2, at
    2.108 %, the removal's defect balanced in two halves; without the contact of the cement
    on the beads the rim inverts again under every halving from 2.7 % on). What was
    removed is counted, in the curve and the program counts, and nothing is removed
    before the bond is crushed."""
    from cemgran.loading import LoadingIncomplete

    cfg = with_value(squeezed_bond_case(tmp_path), "loading.erosion_max_fraction", 0.05)
    try:
        path = load_stage(cfg, tmp_path, body_contact=False)
    except LoadingIncomplete as stop:
        path = stop.path
    log = (tmp_path / "loading" / "freefem.log").read_text()
    with h5py.File(path) as f:
        eroded = f["curve/eroded_area"][:]
        strain = f["curve/strain"][:]
        n_eroded = int(f.attrs["program_eroded"])
    assert np.all(np.diff(eroded) >= 0) and eroded[0] == 0
    # nothing is eroded before the strain where the run without erosion stops (2.1 %)
    assert eroded[strain[1:] < 0.02].max() == 0 and eroded[-1] > 0
    assert n_eroded == sum(int(m) for m in re.findall(r"erosion: removed (\d+) bond", log)) > 0
    cap = float(re.search(r"erosion: at most (\S+) mm2", log).group(1))
    assert 0 < eroded[-1] < 0.2 * cap


def test_body_contact_carries_the_squeezed_bond_further(tmp_path):
    """With the contact of the extruded cement on the beads (the default), the same bond
    is loaded further than without (measured: to 2.24 % of 3 %, against 2.108 % without
    the contact and the erosion), and the pairs of bodies that came into contact are
    recorded."""
    from cemgran.loading import LoadingIncomplete

    cfg = squeezed_bond_case(tmp_path)
    try:
        path = load_stage(cfg, tmp_path)
        reached = cfg.loading.final_strain
    except LoadingIncomplete as stop:
        path, reached = stop.path, stop.strain
    assert reached > 0.0215          # past where the run without contact stops
    with h5py.File(path) as f:
        contacts = f["curve/body_contacts"][:]
        steps = f["curve/step"][:]
        pairs = {tuple(int(t) for t in b) for b in f["contact/bodies"][:]}
        first = f["contact/first_step"][:]
        n_pairs, n_bead_pairs = f.attrs["contact_body_pairs"], f.attrs["contact_bead_pairs"]
        n_own = f.attrs["contact_own_bead_pairs"]
    assert contacts.max() > 0, "the cement should have come into contact with a bead"
    # the pairs of bodies that came into contact: the bond (100001) with one or both of
    # its beads (1, 2), each once; the beads themselves never meet through the bond
    assert pairs and pairs <= {(1, 100001), (2, 100001)}
    assert n_pairs == len(pairs) == len(first) and n_bead_pairs == 0
    assert n_own == n_pairs          # every one the bond folded onto its own bead
    # first met at the end of an accepted increment: no later than the first step whose
    # last increment ends with a pair active
    assert 1 <= first.min() <= steps[np.argmax(contacts > 0)]


# ----------------------------------------------------------------------------- small packing


@pytest.mark.slow      # small's whole loading: about 3 min on one core
def test_small_packing_loads_through_the_plateau_to_the_final_strain(tmp_path):
    """The loading of small through the bonds' plastic flow to the final strain: it needs
    the viscous regularisation (a bead hanging on fully plastic bonds is a mechanism for
    Newton) and the ALE mesh motion (a flowing bond inverts its triangles)."""
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    cfg = preset("small")
    pack_stage(cfg, tmp_path)
    mesh_stage(cfg, tmp_path)
    with h5py.File(load_stage(cfg, tmp_path)) as f:
        assert f.attrs["completed"] == 1
        strain = f["curve/strain"][:]
        stress = macro_stress(f)
        d_ave = f["curve/d_ave"][:]
        n_dm = f["curve/n_damaged_bonds"][:]
        states = sorted(f["states"])
        ale = int(f.attrs["program_ale_moves"])
        m0 = float(f.attrs["M0_GPa"]) * 1e3
    assert strain[-1] == pytest.approx(cfg.loading.final_strain, rel=1e-9)
    assert len(states) == len(cfg.loading.states)
    assert ale > 0                           # the plateau needs the ALE motion
    early = strain <= 0.001
    np.testing.assert_allclose(stress[early], m0 * strain[early], rtol=0.02)  # linear start
    # then the bonds flow: somewhere past the first damage the tangent modulus falls below
    # a third of its largest value (measured: from 9 GPa to below 0 at 0.6 %; the curve
    # then stiffens again as beads come to touch the walls)
    tangent = np.gradient(stress, strain)
    damaged = strain > float(strain[np.argmax(n_dm > 0)])
    assert tangent[damaged].min() < tangent.max() / 3
    assert stress[-1] > 0.7 * stress.max()                 # which does not collapse
    assert np.all(np.diff(d_ave) >= -1e-12) and d_ave[-1] > 0.005
    assert n_dm[-1] >= 5


def _peak_and_drop(cfg, d) -> tuple[float, float]:
    """σ's first maximum (MPa) and its relative drop to the lowest stress after it."""
    with h5py.File(load_stage(validate(cfg), d)) as f:
        stress = macro_stress(f)
    top = int(np.argmax(stress))
    return float(stress[top]), float(stress[top:].min() / stress[top] - 1)


@pytest.mark.slow      # three loadings of small to 1.1 %: about 5 min on one core
def test_the_softening_after_the_peak_is_converged_in_mesh_and_step(tmp_path):
    """small, seed 1, to 1.1 % at the preset's increment: the stress peaks and falls by a
    quarter (measured: 88.3 MPa, −27.4 %), and neither a coarser section of the bonds (1
    P2 element across instead of 2: −24.2 %) nor half the increment (−25.9 %) changes
    that. The softening is the law's and the sample's, not the discretisation's."""
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    cfg = preset("small")
    for key, value in (("loading.final_strain", 0.0111), ("loading.n_steps", 28),
                       ("loading.states", (0.0, 0.0111))):
        cfg = with_value(cfg, key, value)
    runs = {"preset": cfg, "one element across": with_value(cfg, "mesh.bond_elements_across", 1.0),
            "half the increment": with_value(cfg, "loading.n_steps", 56)}
    result = {}
    for name, c in runs.items():
        d = tmp_path / name.replace(" ", "-")
        pack_stage(c, d)
        mesh_stage(c, d)
        result[name] = _peak_and_drop(c, d)
    peak, drop = result["preset"]
    assert drop < -0.15                                       # it softens
    for name in ("one element across", "half the increment"):
        assert result[name][0] == pytest.approx(peak, rel=0.05), (name, result)
        assert abs(result[name][1] - drop) < 0.04, (name, result)


def test_bonds_thinner_than_freefems_gmsh_floor_are_meshed_and_loaded(tmp_path, monkeypatch):
    """Gaps from 0.25 µm (seed 1 of small): triangles below the 1e-8 mm² gmshload reads in
    mm. Written in mm, the mesh is refused with the keys to change (the loading program
    stopped on it with ``bug : mes < 1e-8 !``); written times MESH_FILE_SCALE, it is meshed
    and its first steps load."""
    from cemgran import meshing
    from cemgran.packing import pack_stage

    cfg = preset("small")
    for key, value in (("packing.g_min", 0.00025), ("loading.final_strain", 0.0004),
                       ("loading.n_steps", 2), ("loading.checkpoint_every", 1),
                       ("loading.states", (0.0, 0.0004))):
        cfg = with_value(cfg, key, value)
    pack_stage(cfg, tmp_path)
    with monkeypatch.context() as m:
        m.setattr(meshing, "MESH_FILE_SCALE", 1.0)
        with pytest.raises(meshing.MeshTooFineError,
                           match="packing.g_min.*bond_elements_across"):
            meshing.mesh_stage(cfg, tmp_path)
    assert not list((tmp_path / "mesh").glob("*.msh"))
    meshing.mesh_stage(cfg, tmp_path)
    areas = meshing.read_msh(tmp_path / "mesh" / "loading.msh").signed_areas()
    assert areas.min() < meshing.FREEFEM_MIN_TRIANGLE_AREA
    with h5py.File(load_stage(validate(cfg), tmp_path)) as f:
        assert f.attrs["completed"] == 1
        assert f["curve/nt"][0] == len(areas)                 # every triangle read
        assert np.all(macro_stress(f)[1:] > 0)
        assert 0 < f.attrs["freefem_longest_silence_s"] < f.attrs["freefem_seconds"]


@pytest.mark.parametrize("first, pieces", [(1.0, 1), (0.25, 3)])
def test_a_remesh_alone_keeps_the_damage(tmp_path, monkeypatch, first, pieces):
    """adaptmesh on |D^p| (the paper's fine/coarse ratio 1/4) in the plastic part of small:
    the transfer keeps every bond's damage integral (a conservative limiter and a per-bond
    correction of the projection's quadrature error), and the balancing solve restores
    equilibrium to the Newton tolerance without committing plastic flow of its own, whether
    it releases the transfer's defect at once or in fractions (a first fraction of 1/4,
    then 1/4 and 1/2: a copy of the step control that starts so)."""
    import cemgran.freefem as freefem
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    if first < 1:
        lib = tmp_path / "edp"
        shutil.copytree(freefem.EDP_DIR, lib, ignore=shutil.ignore_patterns("plugin"))
        control = (lib / "stepcontrol.idp").read_text()
        line = 'real balanceFirst = getARGV("-balance-first", 1.);'
        assert control.count(line) == 1
        (lib / "stepcontrol.idp").write_text(control.replace(line, f"real balanceFirst = {first};"))
        monkeypatch.setattr(freefem, "EDP_DIR", lib)
    cfg = preset("small")
    for key, value in (("loading.final_strain", 0.008), ("loading.n_steps", 20),
                       ("loading.states", (0.0, 0.008)), ("loading.adapt_every", 10)):
        cfg = with_value(cfg, key, value)
    run = tmp_path / "run"
    pack_stage(cfg, run)
    mesh_stage(cfg, run)
    with h5py.File(load_stage(validate(cfg), run)) as f:
        assert f.attrs["completed"] == 1
        r = {k: f["remesh"][k][()] for k in f["remesh"]}
        ndof0 = f["curve/ndof"][0]
        d_ave = f["curve/d_ave"][()]
    assert list(r["step"]) == [10, 20]
    assert np.all(r["pieces"] == pieces)
    assert np.all(r["ndof"] != ndof0)                         # the mesh was adapted
    assert r["d_int_before"][-1] > 0                          # into the damaged part
    assert np.all(r["balanced"] == 1)
    assert np.all(r["residual"] <= cfg.loading.tolerance)
    damaged = r["d_int_before"] > 0
    change = np.abs(r["d_int_transferred"][damaged] / r["d_int_before"][damaged] - 1)
    assert np.all(change < 0.01), change
    np.testing.assert_allclose(r["d_int_balanced"], r["d_int_transferred"], rtol=1e-12)
    assert np.all(np.diff(d_ave) >= -1e-12)


def test_a_remesh_that_cannot_be_balanced_is_undone(tmp_path, monkeypatch):
    """A re-mesh whose balancing solve fails is undone: the run goes on from the mesh and
    the balanced state it started from, so its curve is the curve of the same loading
    never re-meshed. The failure is forced by a copy of the step control in which no
    balance counts as reached."""
    import cemgran.freefem as freefem
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    lib = tmp_path / "edp"
    shutil.copytree(freefem.EDP_DIR, lib, ignore=shutil.ignore_patterns("plugin"))
    control = (lib / "stepcontrol.idp").read_text()
    assert control.count("bool balanced = stepOK;") == 1
    (lib / "stepcontrol.idp").write_text(control.replace("bool balanced = stepOK;",
                                                         "bool balanced = false;"))
    cfg = preset("small")
    for key, value in (("loading.final_strain", 0.004), ("loading.n_steps", 10),
                       ("loading.states", (0.0, 0.004))):
        cfg = with_value(cfg, key, value)
    curves = {}
    for adapt_every in (0, 3):
        run = tmp_path / f"adapt{adapt_every}"
        run_cfg = validate(with_value(cfg, "loading.adapt_every", adapt_every))
        pack_stage(run_cfg, run)
        mesh_stage(run_cfg, run)
        with monkeypatch.context() as m:
            if adapt_every:
                m.setattr(freefem, "EDP_DIR", lib)
            h5 = load_stage(run_cfg, run)
        with h5py.File(h5) as f:
            assert f.attrs["completed"] == 1
            curves[adapt_every] = {k: f["curve"][k][()] for k in ("strain", "ndof", "d_ave")}
            curves[adapt_every]["stress"] = macro_stress(f)
            if adapt_every:
                r = {k: f["remesh"][k][()] for k in f["remesh"]}
                assert int(f.attrs["program_remeshes_undone"]) == 3
    assert list(r["step"]) == [3, 6, 9]
    assert np.all(r["undone"] == 1) and np.all(r["balanced"] == 0)
    assert np.all(r["ndof"] != curves[0]["ndof"][0])          # a new mesh was made ...
    undone, plain = curves[3], curves[0]
    np.testing.assert_array_equal(undone["ndof"], plain["ndof"])   # ... and dropped
    assert undone["d_ave"][-1] > 0                              # into the damaged part
    np.testing.assert_allclose(undone["strain"], plain["strain"], rtol=1e-12)
    np.testing.assert_allclose(undone["stress"], plain["stress"], rtol=1e-5)
    np.testing.assert_allclose(undone["d_ave"], plain["d_ave"], rtol=1e-4,
                               atol=1e-6 * plain["d_ave"].max())


def test_a_resumed_loading_drops_the_states_and_probes_of_an_earlier_stop(tmp_path):
    """A stop state (``states/e<strain>``, not a configured one) and its probes are removed
    before a resumed loading goes past it; the configured states stay."""
    from cemgran.config import load_config
    from cemgran.loading import adopt_stop_state, remove_stop_states

    cfg = load_config("small")
    work = tmp_path / "loading"
    for name in ("initial", "e0.0020", "e0.0031-stop"):
        (work / "states" / name).mkdir(parents=True)
    for probe in ("e0.0031-stop-0.75-y", "e0.0031-stop-1.5-y", "e0.0020-0.75-y"):
        (tmp_path / "probes" / probe).mkdir(parents=True)
    (work / "stop_state").mkdir()
    assert remove_stop_states(cfg, work) == ["e0.0031-stop"]
    assert sorted(p.name for p in (work / "states").iterdir()) == ["e0.0020", "initial"]
    assert [p.name for p in (tmp_path / "probes").iterdir()] == ["e0.0020-0.75-y"]
    assert not (work / "stop_state").exists()
    # an incomplete stop state (no END) is not adopted
    (work / "stop_state").mkdir()
    (work / "stop_state" / "fields.txt").write_text("strain 0.0031 d_int 0\n")
    assert adopt_stop_state(cfg, work) is None
    assert not (work / "stop_state").exists()

    def fields(strain):
        tri = "nv 3 nt 1 nbonds 0\n0 0 1\n1 0 1\n0 1 1\n0 1 2 1\ndof 3\n"
        return f"strain {strain} d_int 0 d_int_clipped 0\n{tri}" + "0 0 0 0 0 0\n" * 3 \
            + "bonds\nEND\n"

    # state 0.002 of `small` is stored at its step's strain, 0.001975 (step 5 of 40 to
    # 1.58 %): a stop there, before any increment of step 6, is that state over again
    (work / "states" / "e0.0020" / "fields.txt").write_text(fields(0.00198))
    (work / "stop_state").mkdir()
    (work / "stop_state" / "fields.txt").write_text(fields(0.00198))
    assert adopt_stop_state(cfg, work) is None
    # a stop a little further on is a state of its own, whatever its rounded name
    (work / "stop_state").mkdir()
    (work / "stop_state" / "fields.txt").write_text(fields(0.00201))
    assert adopt_stop_state(cfg, work) == "e0.0020-stop"
    assert (work / "states" / "e0.0020-stop" / "fields.txt").is_file()
    assert (work / "states" / "e0.0020" / "fields.txt").is_file()


def test_a_loading_whose_mesh_exceeds_its_memory_limit_is_refused_before_it_runs(
        tmp_path, monkeypatch):
    """A mesh of 2 M P2 dofs needs 14 GiB at 7.5 kB a dof: past half of a 24-GiB machine
    the stage refuses it, naming the limit, the dofs and the estimate, before any program
    starts; at 0.7 of it the check passes and returns the estimate."""
    import json

    import cemgran.config as config
    import cemgran.loading as loading
    from cemgran.config import ConfigError

    monkeypatch.setattr(config, "machine_memory_bytes", lambda: 24 * 2.0**30)
    monkeypatch.setattr(loading, "machine_memory_bytes", lambda: 24 * 2.0**30)
    (tmp_path / "mesh").mkdir()
    (tmp_path / "mesh" / "loading.msh").write_text("")
    (tmp_path / "mesh" / "report.json").write_text(
        json.dumps({"loading": {"p2_nodes": 1_000_000}}))
    cfg = preset("small")
    with pytest.raises(ConfigError, match=r"loading\.memory_share = 0\.5 .*2 M P2 dofs, "
                       r"about 14 GiB.*50% of this machine's 24 GiB"):
        load_stage(cfg, tmp_path)
    assert not (tmp_path / "loading").exists()
    roomy = with_value(cfg, "loading.memory_share", 0.7)
    assert loading.check_loading_memory(roomy, tmp_path) == pytest.approx(
        7500 * 2e6 / 2**20)
