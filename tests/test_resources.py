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


def _write_cost_table(out):
    """What the report stage writes of the run's costs, as report/resources.md."""
    from cemgran.report import resources_markdown, stage_resources

    (out / "report").mkdir(exist_ok=True)
    (out / "report" / "resources.md").write_text(resources_markdown(stage_resources(out)))


def test_the_pipeline_records_each_stage_and_the_report_shows_them(tmp_path, monkeypatch):
    big = int(own_mib()) + 120

    def work(name, out, kw):
        if name == "load":               # a loading larger than the driver, for a while
            hold(big, 0.5).wait()
        if name == "report":
            _write_cost_table(out)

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


def test_the_cpu_of_running_descendants_is_read_from_their_stat(tmp_path):
    from cemgran.resources import CLOCK_TICKS, descendants_cpu_s

    def stat(pid, ppid, comm, utime, stime, cutime, cstime):
        d = tmp_path / str(pid)
        d.mkdir()
        rest = " ".join(["0"] * 9)        # fields 5-13 between ppid and utime
        (d / "stat").write_text(f"{pid} ({comm}) R {ppid} {rest} {utime} {stime} "
                                f"{cutime} {cstime} 20 0 1 0\n")

    stat(10, 1, "python", 500, 500, 0, 0)           # the root: not counted
    stat(11, 10, "Free Fem) ++", 100, 20, 3, 2)     # a child, odd name
    stat(12, 11, "sh", 7, 1, 0, 0)                  # a grandchild
    stat(13, 1, "other", 999, 999, 0, 0)            # another tree
    assert descendants_cpu_s(10, tmp_path) == pytest.approx((125 + 8) / CLOCK_TICKS)


# a child that burns 0.5 s of CPU, says so, and burns 0.5 s more
BUSY = ("import time\nt = time.process_time()\nwhile time.process_time() - t < 0.5: pass\n"
        "print('half', flush=True)\nwhile time.process_time() - t < 1.0: pass\n")


def test_the_meter_reports_a_running_child_cpu_so_far():
    seen = []
    with ResourceMeter(0.05, on_progress=seen.append, progress_s=0.1) as m:
        child = subprocess.Popen([sys.executable, "-c", BUSY], stdout=subprocess.PIPE,
                                 text=True)
        assert child.stdout.readline().strip() == "half"
        during = m.so_far().cpu_s        # the child runs: getrusage cannot see it yet
        child.wait()
        time.sleep(0.15)
    assert 0.5 <= during < 1.0
    assert m.result.cpu_s >= 1.0
    assert len(seen) >= 3 and all(b.wall_s >= a.wall_s for a, b in zip(seen, seen[1:]))


# the loading of a fake pipeline in a child process, writing its resources every 0.1 s
KILLED_RUN = """
import sys, time
from pathlib import Path
from cemgran import pipeline
from cemgran.config import load_config
from cemgran.progress import Reporter

def stage(name):
    def run(cfg, out, **kw):
        if name == "load":
            time.sleep(60)
        for o in next(s for s in pipeline.STAGES if s.name == name).outputs:
            (out / o).parent.mkdir(parents=True, exist_ok=True)
            (out / o).write_text(name)
    return run

pipeline._stage_function = stage
pipeline.RESOURCE_SAMPLE_S = 0.05
pipeline.ATTEMPT_RECORD_S = 0.1
out = Path(sys.argv[1])
pipeline.run_pipeline(load_config("small"), out, reporter=Reporter(out / "run.log",
                                                                    stream=None))
"""


def test_an_attempt_killed_without_a_word_is_counted_to_its_last_record(tmp_path,
                                                                        monkeypatch):
    child = subprocess.Popen([sys.executable, "-c", KILLED_RUN, str(tmp_path)])
    record = tmp_path / pipeline.ATTEMPT_FILE
    deadline = time.monotonic() + 60
    import json

    while time.monotonic() < deadline:          # until the loading has run 0.5 s
        if record.is_file() and json.loads(record.read_text()).get("wall_s", 0) >= 0.5:
            break
        time.sleep(0.05)
    child.kill()                                # kill -9: no handler runs
    assert child.wait() == -9
    last = json.loads(record.read_text())
    assert last["stage"] == "load" and pipeline.UNFINISHED not in \
        pipeline.read_resources(tmp_path)

    rep = fake_pipeline(tmp_path, monkeypatch, lambda name, out, kw: time.sleep(0.1))
    pipeline.run_pipeline(load_config("small"), tmp_path, reporter=rep, resume=True)
    res = pipeline.read_resources(tmp_path)
    assert res["load"]["attempts"] == 2
    assert res["load"]["wall_s"] >= last["wall_s"] + 0.1
    assert res["pack"]["attempts"] == 1 and pipeline.UNFINISHED not in res
    assert not record.exists()
    assert "load: an earlier attempt ended without a word" in (tmp_path / "run.log").read_text()


def test_a_loading_stopped_from_outside_is_in_the_report_s_costs(tmp_path, monkeypatch):
    """A loading stopped at its memory limit is not a finished stage, but what it cost is
    the run's cost: the report's table shows its attempt, marked not finished, and counts
    it in the total."""
    from cemgran.loading import LoadingIncomplete

    def work(name, out, kw):
        if name == "load":
            time.sleep(0.5)
            raise LoadingIncomplete(out / "loading.h5", 0.001, 0.0158, "stopped at its "
                                    "memory limit", resumable=True)
        if name == "report":
            _write_cost_table(out)

    rep = fake_pipeline(tmp_path, monkeypatch, work)
    pipeline.run_pipeline(load_config("small"), tmp_path, reporter=rep)
    assert "load" not in pipeline.read_resources(tmp_path)          # not finished
    md = (tmp_path / "report" / "resources.md").read_text()
    row = next(ln for ln in md.splitlines() if ln.startswith("| load "))
    assert row.startswith("| load (not finished: 1 attempt so far) | 0.5s")
    from cemgran.progress import format_duration
    from cemgran.report import stage_resources

    costs = stage_resources(tmp_path)
    assert costs["load"]["unfinished"] and costs["load"]["wall_s"] >= 0.5
    total = format_duration(sum(r["wall_s"] for r in costs.values()))
    assert f"| **all** | {total} |" in md
