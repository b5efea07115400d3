"""What a stage costs (cemgran.resources): the process tree's memory, wall and CPU time."""

import subprocess
import sys
import time

import pytest

from cemgran import pipeline
from cemgran.config import load_config
from cemgran.progress import Reporter
from cemgran.resources import ResourceMeter, format_mib, tree_rss_kib

# a child that holds `mib` MiB, touched page by page, then sleeps
HOLD = ("import sys, time; b = bytearray(int(sys.argv[1]) * 2**20); "
        "b[::4096] = b'x' * len(b[::4096]); print('ready', flush=True); "
        "time.sleep(float(sys.argv[2]))")


def hold(mib, seconds):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(mib), str(seconds)],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    return p


def fake_proc(root, procs):
    """A /proc with ``procs`` = {pid: (ppid, comm, resident pages)}."""
    for pid, (ppid, comm, pages) in procs.items():
        d = root / str(pid)
        d.mkdir()
        (d / "stat").write_text(f"{pid} ({comm}) S {ppid} 1 1 0 -1\n")
        (d / "statm").write_text(f"1000 {pages} 10 1 0 50 0\n")
    (root / "self").mkdir()            # not a pid: skipped
    return root


def test_the_tree_is_walked_through_odd_command_names(tmp_path):
    from cemgran.resources import PAGE_KIB

    proc = fake_proc(tmp_path, {10: (1, "cemgran", 100), 11: (10, "Free Fem) (x", 400),
                                12: (11, "mumps", 50), 13: (1, "other", 9000)})
    total, largest = tree_rss_kib(10, proc=proc)
    assert total == 550 * PAGE_KIB           # 13 is not in the tree
    assert largest == 400 * PAGE_KIB
    assert tree_rss_kib(11, proc=proc) == (450 * PAGE_KIB, 400 * PAGE_KIB)


def test_a_child_holding_memory_is_counted_in_the_tree():
    before, _ = tree_rss_kib(_self())
    child = hold(200, 30)
    try:
        total, largest = tree_rss_kib(_self())
    finally:
        child.kill()
        child.wait()
    assert total - before >= 195 * 1024
    assert largest >= 195 * 1024


def _self():
    import os

    return os.getpid()


def own_mib():
    """This process's resident memory (pytest with the suite's modules: 100s of MiB)."""
    return tree_rss_kib(_self())[1] / 1024


def test_the_meter_sees_a_peak_of_a_stage_and_its_time():
    big = int(own_mib()) + 150               # larger than this process: the largest one
    with ResourceMeter(interval_s=0.05) as m:
        child = hold(big, 0.6)
        child.wait()
        time.sleep(0.2)
    r = m.result
    assert r.peak_process_mib >= big - 2
    assert r.peak_tree_mib >= r.peak_process_mib
    assert r.wall_s >= 0.8 and r.samples >= 5
    assert r.cpu_s > 0                   # the child's, waited for
    with ResourceMeter(interval_s=0.05) as quiet:
        time.sleep(0.2)
    assert quiet.result.peak_process_mib < big - 100    # a new meter starts from nothing
    with pytest.raises(ValueError, match="interval_s"):
        ResourceMeter(interval_s=0)


def test_format_mib():
    assert format_mib(512.3) == "512 MiB"
    assert format_mib(2345.0) == "2.29 GiB"


def fake_pipeline(tmp_path, monkeypatch, work):
    """Stages that call ``work(name, out, kwargs)`` and then write their outputs, the
    memory sampled every 0.05 s; returns a quiet reporter logging to tmp_path/run.log."""
    def stage(name, outputs):
        def run(cfg, out, **kw):
            work(name, out, kw)
            for o in outputs:
                (out / o).parent.mkdir(parents=True, exist_ok=True)
                (out / o).write_text(name)
        return run

    table = {s.name: stage(s.name, s.outputs) for s in pipeline.STAGES}
    monkeypatch.setattr(pipeline, "_stage_function", lambda name: table[name])
    monkeypatch.setattr(pipeline, "RESOURCE_SAMPLE_S", 0.05)
    return Reporter(tmp_path / "run.log", stream=None)


def test_the_pipeline_records_each_stage_and_the_report_shows_them(tmp_path, monkeypatch):
    big = int(own_mib()) + 120

    def work(name, out, kw):
        if name == "load":               # a loading larger than the driver, for a while
            hold(big, 0.5).wait()
        if name == "report":
            from cemgran.report import resources_markdown, stage_resources

            (out / "report").mkdir(exist_ok=True)
            (out / "report" / "resources.md").write_text(
                resources_markdown(stage_resources(out)))

    rep = fake_pipeline(tmp_path, monkeypatch, work)
    pipeline.run_pipeline(load_config("small"), tmp_path, reporter=rep)
    res = pipeline.read_resources(tmp_path)
    assert list(res) == list(pipeline.STAGE_NAMES)
    assert res["load"]["peak_process_mib"] >= big - 2
    assert res["load"]["wall_s"] >= 0.5
    assert res["pack"]["peak_process_mib"] < big - 80
    log = (tmp_path / "run.log").read_text()
    assert "load: done in" in log and "in one process)" in log
    md = (tmp_path / "report" / "resources.md").read_text()
    assert "| load |" in md and "| report |" not in md     # the report's own: not yet
    # a second run is all cached: the figures of the first are kept
    pipeline.run_pipeline(load_config("small"), tmp_path, reporter=rep)
    assert pipeline.read_resources(tmp_path) == res


@pytest.mark.parametrize("resume", [True, False])
def test_a_resumed_stage_counts_the_attempt_that_was_interrupted(tmp_path, monkeypatch,
                                                                 resume):
    # The first attempt of the loading runs 0.4 s and is interrupted; the second runs
    # 0.1 s. Resumed, the stage's figures are both attempts'; started over, the second's.
    attempts = []

    def work(name, out, kw):
        if name == "load":
            attempts.append(kw.get("resume"))
            time.sleep(0.4 if len(attempts) == 1 else 0.1)
            if len(attempts) == 1:
                raise KeyboardInterrupt

    rep = fake_pipeline(tmp_path, monkeypatch, work)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_pipeline(load_config("small"), tmp_path, reporter=rep)
    kept = pipeline.read_resources(tmp_path)[pipeline.UNFINISHED]["load"]
    assert len(kept) == 1 and kept[0]["wall_s"] >= 0.4
    pipeline.run_pipeline(load_config("small"), tmp_path, reporter=rep, resume=resume)
    res = pipeline.read_resources(tmp_path)
    assert pipeline.UNFINISHED not in res
    log = (tmp_path / "run.log").read_text()
    if resume:
        assert res["load"]["attempts"] == 2 and res["load"]["wall_s"] >= 0.5
        assert "over 2 attempts" in log
    else:
        assert res["load"]["attempts"] == 1 and 0.1 <= res["load"]["wall_s"] < 0.4
        assert "over 2 attempts" not in log
    assert res["pack"]["attempts"] == 1
