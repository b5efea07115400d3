"""Ensembles (cemgran.ensemble): definitions, members, scheduling on Dask, failures, resume,
and the report's statistics and bands.

Most tests run members through the real pipeline with fake stages (as
tests/test_pipeline.py's ``fake_stages``) on a Dask cluster of threads. Two run members
through FreeFEM on a local cluster of processes, kill the ensemble while a member's FreeFEM
program runs and resume it: three ``block`` members (fast tier), and three ``small``
packings with one failed member and the report's bands (slow tier).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from lockholder import start_holder
from processes import cmdline, freefem_pids_under

from cemgran import ensemble, pipeline
from cemgran.cli import main
from cemgran.config import ConfigError
from cemgran.freefem import MALLOC_ENV
from cemgran.loading import latest_checkpoint
from cemgran.rundir import RunDirError

# ----------------------------------------------------------------------------- definitions


def test_seeds_ranges_lists_and_both():
    assert ensemble.parse_seeds("1-4") == (1, 2, 3, 4)
    assert ensemble.parse_seeds("1,3,5") == (1, 3, 5)
    assert ensemble.parse_seeds("1-3, 7,10-11") == (1, 2, 3, 7, 10, 11)
    for bad, why in (("3-1", "backwards"), ("1,2,2", "once"), ("a", "integers"),
                     ("1-3,2", "once"), ("", "integers"), ("-2", "integers")):
        with pytest.raises(ConfigError, match=why) as e:
            ensemble.parse_seeds(bad)
        assert e.value.key == "--seeds"


def test_sweep_values_are_read_as_toml():
    sw = ensemble.parse_sweep(["bonds.yield_MPa=120,135.5", "probe.frequencies_MHz=[0.75],"
                               "[1.5, 3.0]", "bonds.damage=true,false",
                               'loading.von_mises="sqrt3/2","sqrt2/3"'])
    assert sw == {"bonds.yield_MPa": (120, 135.5), "probe.frequencies_MHz": ([0.75], [1.5, 3.0]),
                  "bonds.damage": (True, False), "loading.von_mises": ("sqrt3/2", "sqrt2/3")}
    for bad, why in (("bonds.yield_MPa", "key=v1"), ("bonds.yield_MPa=1,,2", "single commas"),
                     ("packing.seed=1,2", "--seeds"), ("bonds.yield_MPa=1,1", "once")):
        with pytest.raises(ConfigError, match=why):
            ensemble.parse_sweep([bad])


def test_every_member_is_validated_before_anything_runs(tmp_path, capsys):
    with pytest.raises(ConfigError, match="bonds.yield_MPa") as e:
        ensemble.define("block", seeds="1-2", sweep=["bonds.yield_MPa=120,-5"])
    assert e.value.value == -5
    with pytest.raises(ConfigError, match="a key among"):
        ensemble.define("block", seeds="1", sweep=["bond.yield_MPa=120"])
    with pytest.raises(ConfigError, match="--seeds"):
        ensemble.define("block", overrides=["packing.seed=3"], seeds="1")
    out = tmp_path / "ens"
    assert main(["ensemble", "--preset", "block", "--seeds", "1-3", "--sweep",
                 "mesh.h_wave=0.05,-1", "--out", str(out)]) == 2
    assert "mesh.h_wave = -1" in capsys.readouterr().err
    assert not out.exists()
    assert main(["ensemble", "--preset", "block", "--out", str(out)]) == 2
    assert "--seeds" in capsys.readouterr().err


def test_member_names_are_safe_and_say_the_seed_and_values():
    ens = ensemble.define("block", seeds="1,12", sweep=["bonds.yield_MPa=120,1e-3",
                                                        "probe.frequencies_MHz=[0.75],[1.5,3.0]",
                                                        "beads.E_GPa=60", "bonds.E_GPa=3.5"])
    members = ens.members()
    names = [m.name for m in members]
    assert len(names) == len(set(names)) == 8
    assert names[0] == "seed1_yield_MPa-120_frequencies_MHz-0.75_beads.E_GPa-60_bonds.E_GPa-3.5"
    assert all(ensemble.RUN_NAME_RE.fullmatch(n) or len(n) > 64 for n in names)
    assert all(set(n) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"
                             "0123456789._-") for n in names)
    m = members[-1]
    assert m.seed == 12 and m.config.packing.seed == 12
    assert m.config.bonds.yield_MPa == 1e-3 and m.config.probe.frequencies_MHz == (1.5, 3.0)
    assert m.case == ("bonds.yield_MPa=0.001, probe.frequencies_MHz=[1.5, 3], "
                      "beads.E_GPa=60, bonds.E_GPa=3.5")


def test_definition_round_trips_and_another_is_refused(tmp_path, capsys):
    ens = ensemble.define("block", overrides=["loading.n_steps=90"], seeds="1-3",
                          sweep=["bonds.yield_MPa=120,150"])
    back = ensemble.Ensemble.from_toml(ens.to_toml())
    assert back.differences(ens) == []
    assert back.base.loading.n_steps == 90 and back.seeds == (1, 2, 3)
    ensemble.claim_ensemble(tmp_path, ens)
    other = ensemble.define("block", seeds="1-4", sweep=["bonds.yield_MPa=120,150"])
    with pytest.raises(RunDirError, match="another definition") as e:
        ensemble.claim_ensemble(tmp_path, other)
    assert "seeds: [1, 2, 3] in the directory, [1, 2, 3, 4] asked" in str(e.value)
    assert "loading.n_steps: 90 in the directory, 60 asked" in str(e.value)
    assert main(["ensemble", "--preset", "block", "--seeds", "1-4", "--out",
                 str(tmp_path)]) == 2
    assert "another definition" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text('name = "block"\n')
    with pytest.raises(RunDirError, match="is a cemgran run"):
        ensemble.claim_ensemble(run, ens)


# ----------------------------------------------------------------------------- statistics


def test_interval95_is_students_t_interval_of_the_mean():
    st = ensemble.interval95([1.0, 2.0, 6.0, None])
    assert st["n"] == 3 and st["mean"] == pytest.approx(3.0)
    assert st["std"] == pytest.approx(math.sqrt(7.0))
    half = 4.302652729911275 * math.sqrt(7.0) / math.sqrt(3)    # t(0.975, 2)
    assert (st["ci_lo"], st["ci_hi"]) == pytest.approx((3.0 - half, 3.0 + half))
    one = ensemble.interval95([2.5])
    assert one["n"] == 1 and one["mean"] == 2.5 and one["std"] is None
    assert ensemble.interval95([])["mean"] is None


def test_band_counts_the_members_that_reached_each_strain():
    full = (np.array([0.0, 0.01, 0.02]), np.array([0.0, 10.0, 20.0]))
    early = (np.array([0.0, 0.01]), np.array([0.0, 14.0]))
    b = ensemble.band([full, early], np.array([0.0, 0.005, 0.01, 0.015, 0.02]))
    assert b["n"] == [2, 2, 2, 1, 1]
    assert b["mean"] == pytest.approx([0.0, 6.0, 12.0, 15.0, 20.0])
    assert b["std"][2] == pytest.approx(np.std([10.0, 14.0], ddof=1))
    assert b["lo"][3] is None and b["hi"][4] is None       # one member: no interval
    half = 12.706204736174707 * b["std"][2] / math.sqrt(2)
    assert b["hi"][2] == pytest.approx(12.0 + half)


# ----------------------------------------------------------------------------- fake members

FAIL_ALWAYS = (2, 20.0)        # (seed, bonds.E_GPa): its probe stage always fails
FAIL_ONCE = (1, 20.0)          # its measure stage fails at the first attempt only
EARLY = 3                      # this seed's loading stops at half its final strain


def _reach(cfg) -> float:
    return 0.5 if cfg.packing.seed == EARLY else 1.0


def _modulus(cfg) -> float:
    """The fake members' M0 (GPa): the swept bond modulus, 1 % more per seed."""
    return cfg.bonds.E_GPa * (1 + 0.01 * cfg.packing.seed)


@pytest.fixture
def fake_members(monkeypatch):
    """Every stage of a member written by hand, realistically enough for the report:
    loading.h5 (curve and attributes), analysis.json (states), summary.json by the report's
    own code. Returns the calls ``[(stage, member name)]``."""
    from cemgran import report

    calls = []

    def mesh(cfg, out, **kw):
        calls.append(("mesh", out.name))
        for o in ("mesh/loading.msh", "mesh/wave.msh", "mesh/labels.json"):
            (out / o).parent.mkdir(parents=True, exist_ok=True)
            (out / o).write_text("mesh")

    def load(cfg, out, **kw):
        calls.append(("load", out.name))
        final = cfg.loading.final_strain * _reach(cfg)
        strain = np.linspace(0, final, 13)
        with h5py.File(out / "loading.h5", "w") as f:
            c = f.create_group("curve")
            c["strain"] = strain
            c["stress"] = 1e3 * _modulus(cfg) * strain
            c["d_ave"] = 0.1 * cfg.packing.seed * strain
            c["packing_fraction"] = np.full(len(strain), 1.0)
            f.attrs.update(M0_GPa=_modulus(cfg), strain_first_plastic=0.01 * cfg.packing.seed,
                           strain_first_damage=np.nan, completed=int(_reach(cfg) == 1.0),
                           stop_reason="" if _reach(cfg) == 1.0 else "no convergence")

    def probe(cfg, out, **kw):
        calls.append(("probe", out.name))
        if (cfg.packing.seed, cfg.bonds.E_GPa) == FAIL_ALWAYS:
            raise RuntimeError("the wave program found no signal")

    def measure(cfg, out, **kw):
        calls.append(("measure", out.name))
        once = out / "failed-once"
        if (cfg.packing.seed, cfg.bonds.E_GPa) == FAIL_ONCE and not once.exists():
            once.write_text("")
            raise OSError("No space left on device")
        reached = cfg.loading.final_strain * _reach(cfg)
        states = [{"name": f"e{s:.4f}", "strain": s, "d_ave": 0.1 * cfg.packing.seed * s,
                   "V_mps": 2000.0, "dV_over_V": -0.1 * cfg.packing.seed * s,
                   "d_macro": 0.2 * s, "thickness_mm": 1.0}
                  for s in cfg.loading.states if s <= reached + 1e-12]
        # probed along x too: Vx / Vy = 1 + 0.1 seed ε
        anisotropy = [{"name": r["name"], "strain": r["strain"], "Vy_mps": 2000.0,
                       "Vx_mps": 2000.0 * (1 + 0.1 * cfg.packing.seed * r["strain"]),
                       "dVx_over_Vx": 0.1 * cfg.packing.seed * r["strain"],
                       "dVy_over_Vy": r["dV_over_V"], "d_ave_x": 0.0, "d_ave_y": 0.0}
                      for r in states]
        (out / "analysis.json").write_text(json.dumps({
            "tof_frequency_MHz": 1.5, "doublet_frequency_MHz": 1.5, "direction": "y",
            "loading": {}, "states": states, "doublet": [], "states_doublet_frequency": [],
            "anisotropy": anisotropy}))

    def report_stage(cfg, out, **kw):
        calls.append(("report", out.name))
        analysis = json.loads((out / "analysis.json").read_text())
        (out / "report").mkdir(exist_ok=True)
        (out / "report" / "summary.json").write_text(
            json.dumps(report.summary(cfg, out, analysis), default=float))
        (out / "report" / "summary.md").write_text("report")

    table = {"mesh": mesh, "load": load, "probe": probe, "measure": measure,
             "report": report_stage}
    monkeypatch.setattr(pipeline, "_stage_function", lambda name: table[name])
    # the stages' keys without their sources: the fake stages are not those sources
    monkeypatch.setattr(pipeline, "source_digest", lambda stage: f"fake {stage}")
    return calls


def test_fake_ensemble_runs_reports_and_resumes(tmp_path, fake_members):
    import pandas as pd

    calls = fake_members
    ens = ensemble.define("block", seeds="1-3", sweep=["bonds.E_GPa=10,20"])
    lines: list[str] = []
    out = ensemble.run_ensemble(ens, tmp_path, workers=2, processes=False, say=lines.append)

    failing = "seed2_E_GPa-20"
    assert sorted(out.finished) == sorted(m.name for m in ens.members() if m.name != failing)
    assert out.failed == {failing: ("probe", "the wave program found no signal")}
    # one line per member as it ends, the failing one with its stage; a retry said
    assert sum(": finished in " in ln for ln in lines) == 5
    assert any(f"{failing}: FAILED at stage probe after 2 attempts" in ln for ln in lines)
    assert any("seed1_E_GPa-20: failed at stage measure (No space left" in ln
               and "attempt 2 of 2" in ln for ln in lines)
    assert any("ensemble: 5 of 6 finished, 1 failed, 0 to go" in ln for ln in lines)
    status = ensemble.read_status(tmp_path)
    assert status[failing]["attempts"] == 2 and status[failing]["stage"] == "probe"
    assert status["seed1_E_GPa-20"] == {**status["seed1_E_GPa-20"], "status": "finished",
                                        "attempts": 2}
    assert (tmp_path / "members" / "seed3_E_GPa-10" / "stages.json").is_file()

    # the table: per sweep value, over the members that reported
    data = json.loads((tmp_path / "ensemble.json").read_text())
    cases = {c["case"]: c for c in data["cases"]}
    assert set(cases) == {"bonds.E_GPa=10", "bonds.E_GPa=20"}
    m0 = {c: next(r for r in cases[c]["table"] if r["key"] == "M0_GPa") for c in cases}
    assert m0["bonds.E_GPa=10"]["n"] == 3
    assert m0["bonds.E_GPa=10"]["mean"] == pytest.approx(10.2)
    assert m0["bonds.E_GPa=10"]["std"] == pytest.approx(0.1)
    half = 4.302652729911275 * 0.1 / math.sqrt(3)
    assert m0["bonds.E_GPa=10"]["ci_hi"] == pytest.approx(10.2 + half)
    assert m0["bonds.E_GPa=10"]["paper"] == 12.6
    assert m0["bonds.E_GPa=20"]["n"] == 2                 # seed 2 failed
    assert m0["bonds.E_GPa=20"]["mean"] == pytest.approx(20 * 1.02)
    # d_ave at 1.2 %: seed 3 stopped at 3 % > 1.2 %, so it counts; in % as the paper's table
    dave = next(r for r in cases["bonds.E_GPa=10"]["table"] if r["key"] == "d_ave_at_1.2%")
    assert dave["n"] == 3 and dave["mean"] == pytest.approx(100 * 0.1 * 2 * 0.012)

    # the bands: the member that stopped early counts up to where it reached
    bands = {(b["quantity"], b["frequency_MHz"], b["direction"]): b
             for b in cases["bonds.E_GPa=10"]["bands"]}
    stress = bands[("stress_MPa", None, None)]
    assert stress["n"][0] == 3 and stress["n"][-1] == 2
    assert stress["strain"][-1] == pytest.approx(0.06)
    j = int(np.argmin(np.abs(np.array(stress["strain"]) - 0.02)))
    s = stress["strain"][j]
    assert stress["mean"][j] == pytest.approx(1e4 * s * (1 + 0.02))
    dvv = bands[("dV_over_V", 1.5, "y")]
    assert dvv["strain"] == pytest.approx([0.0, 0.03, 0.06])
    assert dvv["n"] == [3, 3, 2]
    assert dvv["mean"][1] == pytest.approx(-0.1 * 0.03 * 2)
    assert dvv["mean"][2] == pytest.approx(-0.1 * 0.06 * 1.5)
    dvx = bands[("dV_over_V", 1.5, "x")]
    assert dvx["n"] == [3, 3, 2] and dvx["mean"][1] == pytest.approx(0.1 * 0.03 * 2)
    ratio = bands[("Vx_over_Vy", 1.5, None)]
    assert ratio["mean"][2] == pytest.approx(1 + 0.1 * 0.06 * 1.5)
    early = next(m for m in data["members"] if m["name"] == "seed3_E_GPa-10")
    assert early["status"] == "stopped early" and early["strain_reached"] == pytest.approx(0.03)
    assert next(m for m in data["members"] if m["name"] == failing)["stage"] == "probe"

    # the markdown and the tidy CSV
    md = (tmp_path / "ensemble.md").read_text()
    assert "| M0, initial P-wave modulus (GPa) | §2.5.1, Fig. 4 | 12.6 | 3 | 10.2 | 0.1 |" in md
    assert "1 stopped early: seed3_E_GPa-10 at ε = 3.000 %" in md
    assert f"- {failing}: failed at stage probe: the wave program found no " \
           "signal (2 attempts)" in md
    df = pd.read_csv(tmp_path / "ensemble.csv")
    assert set(df["member"]) == set(out.finished)
    m0_rows = df[df["quantity"] == "M0_GPa"]
    assert len(m0_rows) == 5
    assert m0_rows.groupby("bonds.E_GPa")["value"].mean()[10] == pytest.approx(10.2)
    curve = df[(df["quantity"] == "stress_MPa") & (df["member"] == "seed3_E_GPa-10")]
    assert curve["strain"].max() == pytest.approx(0.03) and len(curve) == 13
    for name in ("stress_strain", "d_ave_strain", "dvv_strain", "d_macro_strain",
                 "anisotropy"):
        assert (tmp_path / "figures" / f"{name}.png").stat().st_size > 10_000
        assert (tmp_path / "figures" / f"{name}.pdf").is_file()

    # again: the finished members are not run, the failed one is tried (twice) again
    n = len(calls)
    lines.clear()
    again = ensemble.run_ensemble(ens, tmp_path, workers=2, processes=False,
                                  say=lines.append)
    assert sorted(again.skipped) == sorted(out.finished) and again.finished == []
    assert {name for _, name in calls[n:]} == {failing}
    assert [s for s, _ in calls[n:]].count("probe") == 2
    assert any("5 of 6 members are finished already" in ln for ln in lines)


def test_a_member_whose_loading_was_stopped_from_outside_is_said_so_and_resumed(
        tmp_path, fake_members, monkeypatch):
    """A member whose loading program is stopped at its memory limit is reported as far as
    it reached, counted as stopped (not finished), and a resumed ensemble runs its loading
    again, and only that member."""
    from cemgran.loading import LoadingIncomplete

    calls = fake_members
    stage_of = pipeline._stage_function
    fake_load = stage_of("load")

    def load(cfg, out, **kw):
        fake_load(cfg, out, **kw)
        marker = out / "stopped-once"
        if cfg.packing.seed == 2 and not marker.exists():
            marker.write_text("")
            with h5py.File(out / "loading.h5", "a") as f:
                f.attrs.update(completed=0, resumable=1)
            raise LoadingIncomplete(out / "loading.h5", 0.5 * cfg.loading.final_strain,
                                    cfg.loading.final_strain, "stopped at its memory limit",
                                    resumable=True)

    monkeypatch.setattr(pipeline, "_stage_function",
                        lambda name: load if name == "load" else stage_of(name))
    ens = ensemble.define("block", seeds="1-2")
    lines: list[str] = []
    out = ensemble.run_ensemble(ens, tmp_path, workers=1, processes=False, say=lines.append)
    stopped = next(m.name for m in ens.members() if m.seed == 2)
    assert out.stopped == [stopped] and stopped not in out.finished and not out.failed
    assert any(f"{stopped}: its load stage was stopped from outside" in ln
               and "--resume" in ln for ln in lines)
    assert ensemble.read_status(tmp_path)[stopped]["status"] == "stopped"
    assert (tmp_path / "members" / stopped / "report" / "summary.json").is_file()

    n = len(calls)
    again = ensemble.run_ensemble(ens, tmp_path, workers=1, processes=False, resume=True,
                                  say=lines.append)
    assert again.finished == [stopped] and again.stopped == []
    assert [c for c in calls[n:] if c[0] == "load"] == [("load", stopped)]


def test_report_before_any_member_ran(tmp_path, capsys):
    ens = ensemble.define("block", seeds="1,3", sweep=["bonds.E_GPa=10"])
    ensemble.claim_ensemble(tmp_path, ens)
    # before anything ran: every member is listed without a report
    assert main(["ensemble-report", str(tmp_path)]) == 0
    md = (tmp_path / "ensemble.md").read_text()
    assert "0 of 2 members reported" in md and "- seed1_E_GPa-10: not run" in md
    assert main(["ensemble-report", str(tmp_path / "nothing")]) == 2
    assert "not a cemgran ensemble" in capsys.readouterr().err


def test_cli_ensemble_resumes_the_stored_definition(tmp_path, fake_members, monkeypatch,
                                                    capsys):
    # threads instead of processes: the fake stages live in this process
    real = ensemble.run_ensemble
    monkeypatch.setattr(ensemble, "run_ensemble",
                        lambda *a, **k: real(*a, **dict(k, processes=False)))
    args = ["ensemble", "--preset", "block", "--seeds", "1,3", "--sweep", "bonds.E_GPa=10",
            "--out", str(tmp_path), "--workers", "2"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "members: 2 finished, 0 finished before, 0 failed" in text
    assert "[2/2] " in text
    assert main(["ensemble", "--out", str(tmp_path), "--resume"]) == 0
    assert "members: 0 finished, 2 finished before, 0 failed" in capsys.readouterr().out
    assert main(["ensemble", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2", "--out",
                 str(tmp_path)]) == 2
    assert "--workers" in capsys.readouterr().err


def test_band_figures_draw_on_a_given_ax_without_pyplot():
    code = ("import sys; import cemgran.figures.ensemble as fe; "
            "assert 'matplotlib.pyplot' not in sys.modules; "
            "from matplotlib.figure import Figure; "
            "b = {'strain': [0, 0.01], 'mean': [0, 1], 'lo': [0, 0.5], 'hi': [0, 1.5], "
            "'n': [3, 2]}; fig = Figure(); ax = fig.add_subplot(); "
            "assert fe.stress_strain({'all': b}, ax=ax) is fig; "
            "assert len(fe.d_ave_strain({'a': b, 'c': b}).axes) == 2; "
            "assert len(fe.dvv_strain({(1.5, 'y'): {'all': b}, (0.75, 'y'): {'all': b}})"
            ".axes) == 4; "
            "assert 'matplotlib.pyplot' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- FreeFEM


def _alive(pid: int) -> bool:
    import psutil

    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@pytest.fixture
def frozen_sources(tmp_path, monkeypatch):
    """The ensemble's processes run a copy of cemgran's sources taken now: the stages' keys
    include their sources' digests, and a source edited in the checkout while the test
    runs would make its finished member look out of date. Plugins are built (or found) in
    the checkout's build directory, by their sources' hash."""
    import shutil

    from cemgran.freefem import EDP_DIR, PACKAGE_DIR, PLUGIN_BUILD_DIR, TEMPLATE_DIR

    src = tmp_path / "src"
    skip = shutil.ignore_patterns("__pycache__")
    shutil.copytree(PACKAGE_DIR, src / "cemgran", ignore=skip)
    for d in (EDP_DIR, TEMPLATE_DIR):
        if not (src / "cemgran" / d.name).is_dir():
            shutil.copytree(d, src / d.name, ignore=skip)
    monkeypatch.setenv("PYTHONPATH", str(src))              # the subprocess
    monkeypatch.syspath_prepend(str(src))                   # the workers it spawns
    monkeypatch.setenv("CEMGRAN_BUILD_DIR", str(PLUGIN_BUILD_DIR))
    found = subprocess.run([sys.executable, "-c", "import cemgran; print(cemgran.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path, check=True).stdout
    assert Path(found.strip()).is_relative_to(src)
    return src


@pytest.mark.freefem
def test_block_ensemble_killed_and_resumed(tmp_path, frozen_sources):
    """Three block members (one with a loading time limit too short to finish), on one
    worker in a subprocess killed (-9) while the second member's FreeFEM runs; then
    resumed on a local cluster of two workers, one killed while it runs the second member:
    the first member is not run again, the second is tried again and finishes."""
    import psutil

    root = tmp_path / "ens"
    cmd = [sys.executable, "-c", "import sys; from cemgran.cli import main; "
           "sys.exit(main(sys.argv[1:]))", "ensemble", "--preset", "block", "--seeds", "1",
           "--sweep", "loading.timeout_s=600,900,0.2", "--out", str(root), "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp_path)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stdout], daemon=True).start()
    seen, t0 = [], time.monotonic()
    while not any("seed1_timeout_s-600: finished in" in ln for ln in seen):
        assert proc.poll() is None, "".join(seen)
        assert time.monotonic() - t0 < 240, "".join(seen)
        try:
            seen.append(lines.get(timeout=1))
        except queue.Empty:
            pass
    second = root / "members" / "seed1_timeout_s-900"
    while not freefem_pids_under(second):
        assert time.monotonic() - t0 < 300, "".join(seen)
        time.sleep(0.05)
    # A program FreeFEM runs (not the version query of the files' provenance) has
    # cemgran's allocator settings, not those Dask gives its workers
    programs = []
    while not programs:
        assert time.monotonic() - t0 < 300, "".join(seen)
        programs = [p for p in freefem_pids_under(second) if b".edp" in cmdline(p)]
    env = dict(kv.split("=", 1) for kv in Path(f"/proc/{programs[0]}/environ")
               .read_text().split("\0") if "=" in kv)
    assert env["MALLOC_TRIM_THRESHOLD_"] == MALLOC_ENV["MALLOC_TRIM_THRESHOLD_"]
    workers = psutil.Process(proc.pid).children(recursive=True)
    first = root / "members" / "seed1_timeout_s-600"
    mtimes = {p: p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file()}
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # the workers and their FreeFEM programs end with the ensemble
    deadline = time.monotonic() + 20
    while (freefem_pids_under(root) or any(w.is_running() and w.status() != "zombie"
                                       for w in workers)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert freefem_pids_under(root) == []
    assert not [w for w in workers if w.is_running() and w.status() != "zombie"]
    assert not (second / "report" / "summary.json").exists()

    # resumed; the worker running the second member's FreeFEM is killed (-9) meanwhile:
    # its FreeFEM ends with it, and the member is tried again on a live worker
    killed: dict[str, int] = {}

    def kill_a_worker():
        t = time.monotonic()
        while time.monotonic() - t < 200 and not killed:
            for pid in freefem_pids_under(second):
                with contextlib.suppress(psutil.Error):
                    worker = psutil.Process(pid).parent()
                    killed.update(freefem=pid, worker=worker.pid)
                    worker.kill()
                    return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_a_worker, daemon=True)
    killer.start()
    ens = ensemble.read_definition(root)
    said: list[str] = []
    out = ensemble.run_ensemble(ens, root, workers=2, resume=True, say=said.append)
    killer.join()
    assert killed and not _alive(killed["freefem"]) and not _alive(killed["worker"])
    assert ensemble.read_status(root)["seed1_timeout_s-900"]["attempts"] == 2
    assert any("seed1_timeout_s-900: failed at stage" in ln and "KilledWorker" in ln
               and "attempt 2 of 2" in ln for ln in said), said
    assert out.skipped == ["seed1_timeout_s-600"]
    assert out.finished == ["seed1_timeout_s-900"]
    stage, reason = out.failed["seed1_timeout_s-0.2"]
    assert stage == "load" and "timed out" in reason
    assert {p: p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file()} == mtimes
    assert any("on a local cluster of 2 workers" in ln for ln in said)

    data = json.loads((root / "ensemble.json").read_text())
    assert [c["reported"] for c in data["cases"]] == [1, 1, 0]
    m0 = [next(r for r in c["table"] if r["key"] == "M0_GPa") for c in data["cases"][:2]]
    assert m0[0]["n"] == 1 and m0[0]["mean"] == pytest.approx(m0[1]["mean"], rel=1e-9)
    assert m0[0]["mean"] > 0
    md = (root / "ensemble.md").read_text()
    assert "- seed1_timeout_s-0.2: failed at stage load: FreeFEM timeout" in md
    for name in ("stress_strain", "dvv_strain", "d_macro_strain"):
        assert (root / "figures" / f"{name}.png").is_file()


def _member_files(member: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in member.rglob("*") if p.is_file()}


@pytest.mark.slow       # three small pipelines, one of them run twice: about 5 min on 2 cores
@pytest.mark.freefem
def test_small_ensemble_with_a_failure_a_kill_and_a_resume(tmp_path, frozen_sources):
    """Three ``small`` packings (seeds 1-3) on a local cluster of two workers. Seed 3's
    directory is held by another writer: the member fails twice at its start and is
    reported, while the two others finish and make the report's bands. Then the writer
    goes, the ensemble is resumed in a subprocess killed (-9) once seed 3's loading has
    written a checkpoint, and resumed again: seed 3's loading goes on from its checkpoint,
    seeds 1 and 2 are not run again, and the bands count three packings."""
    import psutil

    root = tmp_path / "ens"
    ens = ensemble.define("small", overrides=["probe.frequencies_MHz=[1.5]",
                                              "loading.states=[0.0,0.008,0.0158]"],
                          seeds="1-3")
    third = root / "members" / "seed3"
    holder = start_holder(third, seconds=3600)
    try:
        said: list[str] = []
        out = ensemble.run_ensemble(ens, root, workers=2, say=said.append)
    finally:
        holder.kill()
        holder.wait()
    assert sorted(out.finished) == ["seed1", "seed2"]
    stage, reason = out.failed["seed3"]
    assert stage == "start" and f"PID {holder.pid}" in reason
    assert ensemble.read_status(root)["seed3"]["attempts"] == 2
    md = (root / "ensemble.md").read_text()
    assert "- seed3: failed at stage start:" in md
    data = json.loads((root / "ensemble.json").read_text())
    (case,) = data["cases"]
    assert case["reported"] == 2
    stress = next(b for b in case["bands"] if b["quantity"] == "stress_MPa")
    assert max(stress["n"]) == 2
    # two packings: the band has a width where their curves differ
    assert max(hi - lo for hi, lo in zip(stress["hi"], stress["lo"])
               if hi is not None and lo is not None) > 1.0          # MPa
    for name in ("stress_strain", "d_ave_strain", "dvv_strain", "d_macro_strain"):
        assert (root / "figures" / f"{name}.png").is_file()
    finished = {m: _member_files(root / "members" / m) for m in ("seed1", "seed2")}

    # resumed in a subprocess, killed once seed 3's loading has a checkpoint
    cmd = [sys.executable, "-c", "import sys; from cemgran.cli import main; "
           "sys.exit(main(sys.argv[1:]))", "ensemble", "--out", str(root), "--resume",
           "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            cwd=tmp_path)
    t0 = time.monotonic()
    while not (third / "loading" / "ckpt").is_dir() or \
            latest_checkpoint(third / "loading") is None:
        assert proc.poll() is None
        assert time.monotonic() - t0 < 300
        time.sleep(0.1)
    assert freefem_pids_under(third), "seed 3's loading ended before the kill"
    workers = psutil.Process(proc.pid).children(recursive=True)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 20
    while freefem_pids_under(root) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert freefem_pids_under(root) == []
    assert not [w for w in workers if w.is_running() and w.status() != "zombie"]
    assert not (third / "report" / "summary.json").exists()

    said = []
    out = ensemble.run_ensemble(ensemble.read_definition(root), root, workers=2, resume=True,
                                say=said.append)
    assert sorted(out.skipped) == ["seed1", "seed2"] and out.finished == ["seed3"]
    assert {m: _member_files(root / "members" / m) for m in finished} == finished
    with h5py.File(third / "loading.h5", "r") as f:
        assert f.attrs["resumed_from_step"] > 0 and f.attrs["completed"] == 1
    data = json.loads((root / "ensemble.json").read_text())
    assert data["cases"][0]["reported"] == 3
    stress = next(b for b in data["cases"][0]["bands"] if b["quantity"] == "stress_MPa")
    assert max(stress["n"]) == 3
