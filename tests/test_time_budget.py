"""The time budget of a run (benchmarks/time_budget.py): log parsing on made-up logs."""

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "time_budget.py"


@pytest.fixture(scope="module")
def tb():
    spec = importlib.util.spec_from_file_location("time_budget", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod        # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


RUN_LOG = """\
[23:58:00] BLAS: openblas
[23:58:00] pack: running
[23:58:10] pack: done in 10.0s
[23:58:10] mesh: running
[23:58:30] mesh: done in 20.0s
[23:58:30] load: running
[23:59:30] load: step=1 strain=0.0002 stress=3 (1%, left 5m)
[00:01:30] probe ahead: initial at 0.15 MHz along x done
[00:02:30] load: step=2 strain=0.0004 stress=6 (2%, left 5m)
"""

FREEFEM_LOG = """\
loading: nt=10 nv=8 ndof=40
PROGRESS step=1 strain=0.0002 iters=3
WARNING step 2: no convergence in 25 iterations (residual 0.06), cutting the increment
WARNING step 2: the move would distort the mesh (min area -1e-9 vs 1e-6; ...), halving the increment
erosion: the move crushes region 100313 at (1, 2)
WARNING erosion: removed 1 bond triangles (1 crushed), area 1e-9 mm2, 0 interface edges exposed; ...
remesh: distorted move (min area -1 vs 1, region 100 at (1, 2))
PROGRESS step=2 strain=0.0004 iters=40
PROGRESS step=3 strain=0.0006 iters=2
WARNING step 4: the move would distort the mesh (min area -1e-9 vs 1e-6; ...), halving the increment
erosion: the move crushes region 100313 at (1, 2)
WARNING erosion: removed 2 bond triangles (2 crushed), area 1e-9 mm2, 1 interface edges exposed; ...
PROGRESS step=4 strain=0.0008 iters=7
erosion: the move crushes region 100313 at (1, 2)
WARNING erosion refused: 1 crushed triangles, eroded area 0.02 mm2 against at most 0.01
PROGRESS step=5 strain=0.001 iters=3
WARNING step 6: no convergence in 25 iterations (residual 0.06), cutting the increment
loading: nt=10 nv=8 ndof=40
PROGRESS step=6 strain=0.0012 iters=4
"""


def test_clock_lines_run_across_midnight(tb):
    lines = tb.clock_lines(RUN_LOG)
    assert lines[0] == (0.0, "BLAS: openblas")
    # 23:58:00 -> 00:02:30 is 4.5 minutes, not minus 23 h 55
    assert lines[-1][0] == pytest.approx(270.0)
    spans = tb.stage_spans(lines)
    assert spans["pack"] == (0.0, 10.0)
    assert spans["mesh"] == (10.0, 30.0)
    assert spans["load"] == (30.0, None)       # still running


RESUMED_LOG = """\
[01:00:00] BLAS: openblas
[01:00:00] pack: running
[01:00:10] pack: done in 10.0s
[01:00:10] load: running
[01:30:10] load: step=1 strain=0.0002 stress=3 (1%, left 5m)
[02:00:10] BLAS: openblas
[02:00:10] pack: up to date (key 1), skipped
[02:00:10] load: running
[02:10:10] load: FAILED: FreeFEM killed (exit -9)
[02:20:00] BLAS: openblas
[02:20:00] load: running
[02:50:00] load: WARNING: loading stopped at strain 1.394 %
[02:50:00] load: done in 30m00s
[02:50:00] probe: running
[02:55:00] probe: done=1 of=8 state=initial
"""


def test_a_resumed_stage_counts_every_attempt(tb):
    # killed without a word (the session ended), killed with a FAILED line, then done
    lines = tb.clock_lines(RESUMED_LOG)
    tries = tb.stage_attempts(lines)
    assert tries["load"] == [pytest.approx(1800.0), pytest.approx(600.0),
                             pytest.approx(1800.0)]
    assert tries["pack"] == [pytest.approx(10.0)]
    assert tries["probe"] == [pytest.approx(300.0)]        # still running: to the last line
    assert tb.stage_spans(lines)["load"] == (pytest.approx(4800.0), pytest.approx(6600.0))


def test_step_walls_count_from_the_stage_start_then_step_to_step(tb):
    walls = tb.step_walls(tb.clock_lines(RUN_LOG))
    assert walls == {1: pytest.approx(60.0), 2: pytest.approx(180.0)}


def test_step_events_belong_to_the_next_progress_line(tb):
    ev = tb.step_events(FREEFEM_LOG)
    assert ev[1].regular and ev[1].kind() == "regular"
    assert (ev[2].cuts, ev[2].halvings, ev[2].erosions, ev[2].remeshes) == (1, 1, 1, 1)
    assert ev[2].kind() == "re-meshed"          # the costliest thing a step did names it
    assert ev[3].regular
    # a halving, then the erosion: the erosion names the step
    assert (ev[4].halvings, ev[4].erosions) == (1, 1) and ev[4].kind() == "eroded"
    assert ev[5].regular                        # an erosion refused is not one
    assert ev[6].regular                        # the killed attempt before a resume


def test_budget_groups_cpu_by_kind(tb, tmp_path):
    (tmp_path / "loading").mkdir()
    (tmp_path / "run.log").write_text(RUN_LOG)
    (tmp_path / "loading" / "freefem.log").write_text(FREEFEM_LOG)
    cols = ("# step strain stress d_ave packing_fraction n_plastic_bonds n_damaged_bonds area"
            " nt nv ndof iterations residual remeshed contact_length d_int_remesh_change"
            " bead_area d_int ep_max substeps wall_time body_contacts eroded_area")
    rows = ["1 0.0002 3 0 0.77 0 0 300 10 8 40 3 1e-7 0 0 0 200 0 0 1 50 0 0",
            "2 0.0004 6 0 0.77 0 0 300 10 8 40 40 1e-7 1 0 0 200 0 0 3 250 0 0",
            # resumed: the program's clock starts again
            "3 0.0006 6 0 0.77 0 0 300 10 8 40 2 1e-7 0 0 0 200 0 0 1 30 0 0"]
    (tmp_path / "loading" / "curve.txt").write_text("\n".join([cols, *rows]) + "\n")
    b = tb.budget(tmp_path)
    assert b["kinds"]["regular"]["cpu_s"] == pytest.approx(50.0 + 30.0)
    assert b["kinds"]["re-meshed"]["cpu_s"] == pytest.approx(200.0)
    assert b["kinds"]["re-meshed"]["iterations"] == 40
    assert b["probes_ahead_done"] == 1
    assert tb.main([str(tmp_path)]) == 0
