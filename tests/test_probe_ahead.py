"""Probing the loading's states while the loading goes on (cemgran.probe_ahead)."""

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from cemgran import pipeline
from cemgran.config import load_config, with_value
from cemgran.probe_ahead import ProbeAhead, written_states
from cemgran.progress import Reporter


def write_state(out, name, mtime=None):
    d = out / "loading" / "states" / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "mesh.msh").write_text("mesh")
    (d / "fields.txt").write_text("END\n")
    if mtime is not None:
        os.utime(d / "fields.txt", (mtime, mtime))


def wait_for(cond, timeout=10.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.02)


def test_written_states_are_the_complete_ones_of_this_run(tmp_path):
    now = time.time()
    write_state(tmp_path, "e0.0040")
    write_state(tmp_path, "e0.0020", mtime=now - 3600)         # left by an earlier run
    half = tmp_path / "loading" / "states" / "e0.0060"
    half.mkdir()
    (half / "mesh.msh").write_text("mesh")                     # fields.txt not yet renamed
    write_state(tmp_path, "initial")
    assert written_states(tmp_path, now - 1) == ["initial", "e0.0040"]
    # a resumed loading keeps e0.0020: it counts, the half-written e0.0060 still does not
    assert written_states(tmp_path, now - 1, kept=["e0.0020", "e0.0060"]) == [
        "initial", "e0.0020", "e0.0040"]
    assert written_states(tmp_path / "nothing", now) == []


def test_states_are_probed_as_they_are_written_and_the_rest_cancelled(tmp_path):
    cfg = load_config("small")
    cfg = with_value(cfg, "probe.frequencies_MHz", (0.75, 1.5))
    cfg = with_value(cfg, "probe.directions", ("y",))
    ran, release = [], threading.Event()

    def task(args):
        _, out, state, f, d, pol = args
        ran.append((state, f, d))
        if state == "e0.0080":
            release.wait(10)          # a long probe still running when the loading ends
        return f"{out}/{state}"

    lines = []
    write_state(tmp_path, "e0.0020", mtime=time.time() - 3600)  # stale: not probed ahead
    ahead = ProbeAhead(cfg, tmp_path, 1, log=lines.append, poll_s=0.02,
                       executor=ThreadPoolExecutor(1), task=task)
    write_state(tmp_path, "initial")
    wait_for(lambda: len(ran) == 2)
    assert ran == [("initial", 0.75, "y"), ("initial", 1.5, "y")]
    write_state(tmp_path, "e0.0080")
    wait_for(lambda: len(ran) == 3)
    write_state(tmp_path, "e0.0158")              # queued behind the running probe
    wait_for(lambda: ("e0.0158", 1.5, "y", "P") in ahead.futures)
    threading.Timer(0.2, release.set).start()
    outcome = ahead.finish()
    assert outcome[("initial", 0.75, "y", "P")] == "done"
    assert outcome[("e0.0080", 0.75, "y", "P")] == "done"     # it was running: waited for
    assert outcome[("e0.0080", 1.5, "y", "P")] == "cancelled"  # not started: the stage's
    assert outcome[("e0.0158", 0.75, "y", "P")] == "cancelled"
    assert ("e0.0020", 0.75, "y", "P") not in outcome
    assert any("e0.0080 at 0.75 MHz along y done" in s for s in lines)


def test_shear_probes_are_probed_ahead_after_the_state_s_p_probes(tmp_path):
    cfg = with_value(load_config("small"), "probe.frequencies_MHz", (0.75,))
    cfg = with_value(cfg, "probe.directions", ("y", "x"))
    cfg = with_value(cfg, "probe.polarisations", ("P", "S"))
    ran, lines = [], []
    ahead = ProbeAhead(cfg, tmp_path, 1, log=lines.append, poll_s=0.02,
                       executor=ThreadPoolExecutor(1),
                       task=lambda args: ran.append((args[2], args[4], args[5])))
    write_state(tmp_path, "e0.0040")
    wait_for(lambda: len(ran) == 4)
    ahead.finish()
    assert ran == [("e0.0040", "y", "P"), ("e0.0040", "x", "P"),
                   ("e0.0040", "y", "S"), ("e0.0040", "x", "S")]
    assert any(s.endswith("e0.0040 at 0.75 MHz along x (S) queued") for s in lines)
    assert any(s.endswith("e0.0040 at 0.75 MHz along x queued") for s in lines)


def test_the_states_a_resumed_loading_keeps_are_probed_at_once(tmp_path):
    cfg = with_value(load_config("small"), "probe.directions", ("y",))
    hour_ago = time.time() - 3600
    write_state(tmp_path, "initial", mtime=hour_ago)     # before the interruption
    write_state(tmp_path, "e0.0040", mtime=hour_ago)     # after the checkpoint: rewritten
    ran = []
    ahead = ProbeAhead(cfg, tmp_path, 1, poll_s=60, executor=ThreadPoolExecutor(1),
                       task=lambda args: ran.append(args[2]), kept=["initial"])
    # submitted by the first look, not after the first 60-s poll
    wait_for(lambda: len(ran) == len(cfg.probe.frequencies_MHz))
    ahead.finish()
    assert set(ran) == {"initial"}


def test_only_the_listed_states_are_probed_ahead(tmp_path):
    cfg = with_value(load_config("small"), "probe.states", ("e0.0080",))
    ahead = ProbeAhead(cfg, tmp_path, 1, poll_s=60, executor=ThreadPoolExecutor(1),
                       task=lambda args: "ok")
    write_state(tmp_path, "initial")
    write_state(tmp_path, "e0.0080")
    assert {t[0] for t in ahead.ready()} == {"e0.0080"}
    ahead.finish()
    with pytest.raises(ValueError, match="workers"):
        ProbeAhead(cfg, tmp_path, 0)


@pytest.mark.freefem
@pytest.mark.slow      # a whole small pipeline with probes ahead: about 4 min on one core
def test_the_pipeline_probes_during_the_loading_and_keeps_those_probes(tmp_path):
    # small, the demo's preset, on two cores: the probes made beside the loading are the
    # probe stage's (same key), so none of them is run twice.
    cfg = load_config("small")
    rep = Reporter(tmp_path / "run.log", stream=None)
    pipeline.run_pipeline(cfg, tmp_path, jobs=2, reporter=rep)
    log = (tmp_path / "run.log").read_text()
    made = int(log.split("probe ahead: ")[-1].split()[0])
    assert made >= 2
    loading_done = (tmp_path / "loading.h5").stat().st_mtime
    probes = sorted((tmp_path / "probes").glob("*/probe.h5"))
    assert len(probes) == 12
    # some finished while the loading ran (the others it was busy with are waited for)
    assert sum(p.stat().st_mtime < loading_done for p in probes) >= 2
    # every probe ran once: its directory's log holds one factorisation
    for p in probes:
        assert (p.parent / "freefem.log").read_text().count("stage=factorised") == 1, p


ORPHAN_SCRIPT = '''
import os, sys, time
from pathlib import Path
from cemgran.config import load_config
from cemgran.probe_ahead import ProbeAhead


def slow_probe(args):
    # a child of its own, started as cemgran.freefem.run starts a FreeFEM program (it dies
    # with its parent)
    import subprocess
    from cemgran.freefem import _die_with_parent
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"],
                             preexec_fn=_die_with_parent)
    (Path(args[1]) / "worker.pids").write_text(f"{os.getpid()} {child.pid}")
    try:
        child.wait()
    finally:
        child.kill()
    return "never"


if __name__ == "__main__":
    out = Path(sys.argv[1])
    ahead = ProbeAhead(load_config("small"), out, workers=1, poll_s=0.05, task=slow_probe)
    d = out / "loading" / "states" / "initial"
    d.mkdir(parents=True)
    (d / "mesh.msh").write_text("mesh")
    (d / "fields.txt").write_text("END")
    if sys.argv[2:] == ["abort"]:          # as the pipeline does on an interrupt
        while not (out / "worker.pids").is_file():
            time.sleep(0.05)
        ahead.abort()
        sys.exit(0)
    time.sleep(600)
'''


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _kill_all(parent, pids):
    import signal

    parent.kill()
    if pids.is_file():
        for pid in map(int, pids.read_text().split()):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_probe_worker_ends_with_its_killed_run(tmp_path):
    # kill -9 of `cemgran run` during a probe ahead: its worker process, and the program
    # the probe was running, end too instead of going on with the queued probes.
    import signal
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(ORPHAN_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    pids = tmp_path / "worker.pids"
    try:
        wait_for(pids.is_file, timeout=60)
        worker, child = map(int, pids.read_text().split())
        assert _alive(worker) and _alive(child)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        wait_for(lambda: not _alive(worker) and not _alive(child), timeout=15)
    finally:
        _kill_all(parent, pids)


def test_an_interrupted_run_ends_its_running_probes_at_once(tmp_path):
    # Ctrl-C or a kill of `cemgran run` during the loading: ProbeAhead.abort ends the
    # workers and their programs instead of waiting for the probes (minutes each).
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(ORPHAN_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path), "abort"])
    pids = tmp_path / "worker.pids"
    try:
        assert parent.wait(timeout=90) == 0      # the probe itself would sleep 600 s
        worker, child = map(int, pids.read_text().split())
        wait_for(lambda: not _alive(worker) and not _alive(child), timeout=15)
    finally:
        _kill_all(parent, pids)
