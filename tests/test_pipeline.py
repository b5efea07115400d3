"""Pipeline: stage cache keys, skipping, invalidation, failure messages, resume."""

import json

import pytest

from cemgran import pipeline
from cemgran.config import load_config
from cemgran.progress import Reporter, eta, format_duration


@pytest.fixture
def fake_stages(monkeypatch):
    calls = []

    def make(name, outputs):
        def stage(cfg, out, **kw):
            calls.append((name, kw.get("resume")))
            for o in outputs:
                p = out / o
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_text(name)
        return stage

    table = {s.name: make(s.name, s.outputs) for s in pipeline.STAGES}
    monkeypatch.setattr(pipeline, "_stage_function", lambda name: table[name])
    return calls, table


def quiet(tmp_path):
    return Reporter(tmp_path / "run.log", stream=None)


def test_second_identical_run_is_all_cached(tmp_path, fake_stages):
    calls, _ = fake_stages
    cfg = load_config("small")
    first = pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    assert set(first.values()) == {"ran"}
    n = len(calls)
    second = pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    assert set(second.values()) == {"cached"}
    assert len(calls) == n
    assert (tmp_path / "config.toml").read_text() == cfg.to_toml()


def test_report_command_measures_again_what_a_later_probe_added(tmp_path, fake_stages,
                                                                 monkeypatch):
    # `cemgran probe --state S` after a run leaves the stage keys as they were: the report
    # command must not take the measurement as up to date.
    from cemgran import cli

    calls, _ = fake_stages
    cfg = load_config("small")
    pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    calls.clear()
    status = pipeline.run_pipeline(cfg, tmp_path, stages=("measure", "report"),
                                   reporter=quiet(tmp_path))
    assert status == {"measure": "cached", "report": "cached"} and calls == []
    monkeypatch.setattr(cli, "_reporter", quiet)
    assert cli.main(["report", "--out", str(tmp_path)]) == 0
    assert [c[0] for c in calls] == ["measure", "report"]


def test_changed_probe_section_reruns_probe_and_later_only(tmp_path, fake_stages):
    calls, _ = fake_stages
    pipeline.run_pipeline(load_config("small"), tmp_path, reporter=quiet(tmp_path))
    calls.clear()
    cfg2 = load_config("small", overrides=["probe.n_receivers=100"])
    status = pipeline.run_pipeline(cfg2, tmp_path, reporter=quiet(tmp_path))
    assert [c[0] for c in calls] == ["probe", "measure", "report"]
    assert status["pack"] == status["mesh"] == status["load"] == "cached"


def test_missing_output_reruns_stage_and_everything_after(tmp_path, fake_stages):
    calls, _ = fake_stages
    cfg = load_config("small")
    pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    (tmp_path / "mesh" / "wave.msh").unlink()
    calls.clear()
    pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    assert [c[0] for c in calls] == ["mesh", "load", "probe", "measure", "report"]


def test_failure_names_stage_keeps_dir_and_says_how_to_resume(tmp_path, fake_stages,
                                                              monkeypatch):
    calls, table = fake_stages

    def broken(cfg, out, **kw):
        calls.append(("load", kw.get("resume")))
        raise RuntimeError("step 12 did not converge")

    table["load"] = broken
    cfg = load_config("small")
    with pytest.raises(pipeline.StageError) as err:
        pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    msg = str(err.value)
    assert "stage 'load' failed" in msg and "step 12" in msg and "--resume" in msg
    done = json.loads((tmp_path / "stages.json").read_text())
    assert set(done) == {"pack", "mesh"}  # the failed stage is not recorded as done
    assert "FAILED" in (tmp_path / "run.log").read_text()
    # After the fix, --resume reaches the loading stage with resume=True, skipping pack/mesh.
    calls.clear()

    def fixed(cfg, out, **kw):
        calls.append(("load", kw.get("resume")))
        (out / "loading.h5").write_text("ok")

    table["load"] = fixed
    pipeline.run_pipeline(cfg, tmp_path, resume=True, reporter=quiet(tmp_path))
    assert calls[0] == ("load", True)
    assert [c[0] for c in calls] == ["load", "probe", "measure", "report"]


@pytest.mark.parametrize("resumable", [True, False])
def test_a_loading_stopped_from_outside_is_continued_by_a_resume(tmp_path, fake_stages,
                                                                  resumable):
    """A loading stopped by its memory limit or a kill (resumable) lets the later stages
    take what it reached but is not recorded as done, so --resume runs it again; a stop
    of the loading itself (no convergence) is its result, and --resume keeps it."""
    from cemgran.loading import LoadingIncomplete

    calls, table = fake_stages

    def stopped(cfg, out, **kw):
        calls.append(("load", kw.get("resume")))
        (out / "loading.h5").write_text("reached")
        raise LoadingIncomplete(out / "loading.h5", 0.01, 0.0158, "stopped",
                                resumable=resumable)

    loads, table["load"] = table["load"], stopped
    cfg = load_config("small")
    status = pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    assert status["load"] == ("stopped" if resumable else "ran")
    assert status["probe"] == status["report"] == "ran"
    done = json.loads((tmp_path / "stages.json").read_text())
    assert ("load" in done) is not resumable
    unfinished = json.loads((tmp_path / "resources.json").read_text()).get("unfinished", {})
    assert ("load" in unfinished) is resumable
    if resumable:
        assert "--resume` continues it" in (tmp_path / "run.log").read_text()
    calls.clear()
    table["load"] = loads       # the fixture's: writes loading.h5 and returns
    pipeline.run_pipeline(cfg, tmp_path, resume=True, reporter=quiet(tmp_path))
    assert [c[0] for c in calls] == (["load", "probe", "measure", "report"] if resumable
                                     else [])


def test_block_skips_packing(tmp_path, fake_stages):
    status = pipeline.run_pipeline(load_config("block"), tmp_path, reporter=quiet(tmp_path))
    assert status["pack"] == "skipped" and status["mesh"] == "ran"


def test_keys_chain_through_stages():
    a = pipeline.stage_keys(load_config("small"))
    b = pipeline.stage_keys(load_config("small", overrides=["packing.seed=9"]))
    assert all(a[s] != b[s] for s in pipeline.STAGE_NAMES)
    c = pipeline.stage_keys(load_config("small", overrides=["dvv.mwcs_step_us=0.5"]))
    assert [s for s in pipeline.STAGE_NAMES if a[s] != c[s]] == ["measure", "report"]


def test_durations_and_eta():
    assert format_duration(4.24) == "4.2s"
    assert format_duration(65) == "1m05s"
    assert format_duration(3725) == "1h02m"
    assert eta(10.0, 0.25) == pytest.approx(30.0)
    assert format_duration(eta(1.0, 0.0)) == "?"


def test_time_left_of_a_resumed_stage_is_from_its_own_pace(monkeypatch):
    # A loading resumed at 90 %: its first step ends 150 s after the start at 91 %, the
    # next 150 s later at 92 %. The time left is 8 steps of 150 s, not the 26 s an
    # extrapolation from the stage's start over 92 % would say.
    import io

    from cemgran import progress

    clock = [1000.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: clock[0])
    out = io.StringIO()
    rep = Reporter(stream=out, min_interval=0.0)
    cb = rep.callback("load", "strain", 1.0)
    for t, f in ((1150.0, 0.91), (1300.0, 0.92), (1450.0, 0.93)):
        clock[0] = t
        cb({"strain": f})
    lines = out.getvalue().splitlines()
    assert "left 20m00s" in lines[1] and "left 17m30s" in lines[2]
    assert rep.elapsed("load") == pytest.approx(450.0)   # the stage's own time is untouched


def test_incomplete_loading_goes_on_with_the_states_reached(tmp_path, fake_stages):
    from cemgran.loading import LoadingIncomplete

    calls, table = fake_stages

    def stops_early(cfg, out, **kw):
        calls.append(("load", kw.get("resume")))
        (out / "loading.h5").write_text("partial")
        raise LoadingIncomplete(out / "loading.h5", 0.0047, 0.0158,
                                "ERROR step=12 strain=0.0047 residual=0.02 cuts=5")

    table["load"] = stops_early
    rep = quiet(tmp_path)
    status = pipeline.run_pipeline(load_config("small"), tmp_path, reporter=rep)
    assert status["load"] == "ran" and status["report"] == "ran"
    log = (tmp_path / "run.log").read_text()
    assert "loading stopped at strain 0.470 % of 1.580 %" in log and "step=12" in log


def test_a_change_of_a_stage_source_runs_it_and_the_later_stages_again(tmp_path, fake_stages,
                                                                       monkeypatch):
    # A fix of the loading program (a template, an .idp, loading.py) must not leave a run
    # made with the old program up to date; the packing and the mesh stay cached.
    calls, _ = fake_stages
    cfg = load_config("small")
    before = pipeline.stage_keys(cfg)
    assert before == pipeline.stage_keys(cfg)
    assert set(pipeline.STAGE_SOURCES) == set(pipeline.STAGE_NAMES)
    for name in pipeline.STAGE_NAMES:    # every pattern names files that exist
        assert pipeline.source_digest(name) != pipeline.digest({})
    pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    real = pipeline.source_digest
    monkeypatch.setattr(pipeline, "source_digest",
                        lambda name: real(name) + ("changed" if name == "load" else ""))
    after = pipeline.stage_keys(cfg)
    assert [after[s] == before[s] for s in pipeline.STAGE_NAMES] == \
        [True, True, False, False, False, False]
    calls.clear()
    status = pipeline.run_pipeline(cfg, tmp_path, reporter=quiet(tmp_path))
    assert status == {"pack": "cached", "mesh": "cached", "load": "ran", "probe": "ran",
                      "measure": "ran", "report": "ran"}
    assert [c[0] for c in calls] == ["load", "probe", "measure", "report"]


@pytest.mark.parametrize("stop", [KeyboardInterrupt(), SystemExit(143)])
def test_an_interrupted_or_killed_stage_says_how_to_resume(tmp_path, fake_stages, stop):
    # Ctrl-C, or a kill: the CLI turns SIGTERM into SystemExit(143) (a process that dies
    # of the signal itself leaves no word of it in run.log)
    calls, table = fake_stages

    def interrupted(cfg, out, **kw):
        raise stop

    table["load"] = interrupted
    with pytest.raises(type(stop)):
        pipeline.run_pipeline(load_config("small"), tmp_path, reporter=quiet(tmp_path))
    log = (tmp_path / "run.log").read_text()
    assert "load: interrupted" in log and "--resume" in log
    assert set(json.loads((tmp_path / "stages.json").read_text())) == {"pack", "mesh"}
