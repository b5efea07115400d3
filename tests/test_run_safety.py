"""Run safety: no shell, safe program text, one writer per run directory, a run directory
belongs to its configuration, safe defaults, a content-checked cache, strict validation."""

import math
import os
import re
import signal
import time
from pathlib import Path

import pytest
from lockholder import start_holder

from cemgran import cli, pipeline
from cemgran.config import ConfigError, RunConfig, load_config, to_dict
from cemgran.freefem import ROOT, UnsafeTextError, edp_literal, render
from cemgran.progress import Reporter
from cemgran.rundir import LOCK_NAME, RunDirError, RunLock

# ----------------------------------------------------------------------------- fixtures


@pytest.fixture
def fake_stages(monkeypatch):
    """Every stage replaced by one that writes its declared outputs (no FreeFEM)."""
    calls = []

    def make(name, outputs):
        def stage(cfg, out, **kw):
            calls.append(name)
            for o in outputs:
                p = out / o
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_text(f"{name} of seed {cfg.packing.seed}\n" * 50)
            if name == "probe":
                p = out / "probes" / "initial-1.5-y" / "probe.h5"
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_text("probe\n" * 50)
        return stage

    table = {s.name: make(s.name, s.outputs) for s in pipeline.STAGES}
    monkeypatch.setattr(pipeline, "_stage_function", lambda name: table[name])
    # the stage keys hold the source files' text: fixed here, so a concurrent edit of the
    # tree cannot change a key between two runs of one test
    monkeypatch.setattr(pipeline, "source_digest", lambda stage: stage)
    monkeypatch.setattr(cli, "_reporter", lambda out: Reporter(out / "run.log", stream=None))
    return calls


def files_of(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and p.name != LOCK_NAME}


# ----------------------------------------------------------------------------- no shell


def test_no_program_or_module_builds_a_shell_command():
    """FreeFEM's exec/system hand a string to a shell; Python's shell=True likewise."""
    offenders = []
    for path in list((ROOT / "edp").glob("*.idp")) + list((ROOT / "edp").glob("*.edp")) \
            + list((ROOT / "templates").glob("*.j2")):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("//", 1)[0]
            if re.search(r"\b(exec|system)\s*\(", code):
                offenders.append(f"{path.name}:{n}: {line.strip()}")
    for path in (ROOT / "cemgran").rglob("*.py"):
        text = path.read_text()
        for pattern in (r"shell\s*=\s*True", r"os\.system\(", r"os\.popen\("):
            if re.search(pattern, text):
                offenders.append(f"{path.name}: {pattern}")
    assert offenders == []


def test_strings_in_programs_are_printable_ascii_without_quotes(tmp_path):
    assert edp_literal("states/e0.0020") == '"states/e0.0020"'
    for bad in ('a"b', "a\\b", "x\ny", "é", "\x07"):
        with pytest.raises(UnsafeTextError):
            edp_literal(bad)
    # any value rendered raw (a comment, say) may not hold a newline either
    with pytest.raises(UnsafeTextError, match="newline"):
        render("wave.edp.j2", tmp_path / "w.edp", state="x\ntouch PWNED //")


@pytest.mark.parametrize("name", ["a\ntouch PWNED", "x;id", "a b", "", "é", "n" * 65])
def test_a_run_name_outside_the_safe_alphabet_is_refused(tmp_path, name):
    path = tmp_path / "evil.toml"
    path.write_text(f"name = {to_toml_string(name)}\n")
    with pytest.raises(ConfigError, match="name"):
        load_config("small", path)


def to_toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def test_the_loading_program_names_no_path_of_the_user(tmp_path):
    """The rendered program reads and writes only in its own directory."""
    from cemgran.loading import render_program

    run = tmp_path / "runs" / "a b;c'd\"é$(id)"
    run.mkdir(parents=True)
    program, _ = render_program(load_config("block"), run)
    text = program.read_text()
    assert str(tmp_path) not in text and "$(id)" not in text
    assert (program.parent / "states").is_dir() and (program.parent / "ckpt").is_dir()


@pytest.mark.freefem
def test_a_run_goes_end_to_end_in_a_directory_with_spaces_quotes_and_accents(tmp_path):
    """Every stage of `small` (cut short) in a directory whose name a shell would split,
    end and run."""
    out = tmp_path / "runs" / "my run; it's \"quoted\" é$(touch PWNED)"
    args = ["run", "--preset", "small", "--out", str(out),
            "--set", "loading.final_strain=0.002", "--set", "loading.n_steps=4",
            "--set", "loading.states=[0.0, 0.002]", "--set", "loading.checkpoint_every=2",
            "--set", "probe.frequencies_MHz=[1.5]", "--set", "probe.snapshots_us=[]"]
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert cli.main(args) == 0
    finally:
        os.chdir(cwd)
    assert not list(tmp_path.rglob("PWNED"))
    assert (out / "report" / "summary.json").is_file()
    assert (out / "loading" / "states" / "e0.0020" / "fields.txt").is_file()
    assert list((out / "probes").glob("*/probe.h5"))
    # nothing was made outside the run directory
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [out.name]


# ----------------------------------------------------------------------------- one writer


def test_a_second_writer_refuses_at_once_naming_the_holder(tmp_path, fake_stages, capsys):
    run = tmp_path / "run"
    holder = start_holder(run)
    try:
        t0 = time.monotonic()
        assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 2
        assert time.monotonic() - t0 < 5
        err = capsys.readouterr().err
        assert f"PID {holder.pid}" in err and "holder-of-the-lock" in err
        assert fake_stages == []
        with pytest.raises(RunDirError, match=str(holder.pid)):
            pipeline.run_pipeline(load_config("small"), run)
    finally:
        holder.kill()
        holder.wait()


def test_a_lock_left_by_kill_9_is_taken_over_with_a_message(tmp_path, fake_stages, capsys):
    run = tmp_path / "run"
    holder = start_holder(run)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    assert str(holder.pid) in (run / LOCK_NAME).read_text()     # the lock file stays
    assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 0
    err = capsys.readouterr().err
    assert f"stale lock of PID {holder.pid}" in err
    assert "report" in fake_stages


def test_the_lock_is_reentrant_within_a_process_and_released_after(tmp_path):
    with RunLock(tmp_path), RunLock(tmp_path):
        pass
    with RunLock(tmp_path):
        pass
    assert (tmp_path / LOCK_NAME).read_text() == ""


def test_read_only_commands_take_no_lock(tmp_path, capsys):
    """`cemgran dvv` reads a run's records while the run is being written."""
    import numpy as np
    from obspy import Stream, Trace

    run = tmp_path / "run"
    holder = start_holder(run)
    try:
        t = np.arange(2000) / 100.0
        data = np.exp(-((t - 5) ** 2)) * np.sin(2 * math.pi * 3 * t)
        for name in ("a", "b"):
            Stream([Trace(data.copy(), header={"sampling_rate": 100.0})]).write(
                str(run / f"{name}.mseed"), format="MSEED")
        assert cli.main(["dvv", str(run / "a.mseed"), str(run / "b.mseed")]) == 0
    finally:
        holder.kill()
        holder.wait()


# ----------------------------------------------------------------------------- ownership


def test_another_configuration_is_refused_naming_the_keys_and_deletes_nothing(
        tmp_path, fake_stages, capsys):
    run = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 0
    before = files_of(run)
    fake_stages.clear()
    assert cli.main(["run", "--preset", "small", "--set", "packing.seed=7",
                     "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "packing.seed: 1 in the directory, 7 asked" in err
    assert "--force" in err and "new --out" in err
    assert fake_stages == [] and files_of(run) == before


def test_force_moves_the_old_results_aside(tmp_path, fake_stages, capsys):
    run = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 0
    before = files_of(run)
    assert cli.main(["run", "--preset", "small", "--set", "packing.seed=7", "--out", str(run),
                     "--force"]) == 0
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.superseded-")]
    assert len(aside) == 1 and files_of(aside[0]) == before
    assert "seed = 7" in (run / "config.toml").read_text()
    assert "packing.h5" in files_of(run) and "moved to" in capsys.readouterr().err


def test_the_same_configuration_goes_on_with_its_cache(tmp_path, fake_stages):
    run = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 0
    fake_stages.clear()
    assert cli.main(["run", "--out", str(run)]) == 0          # the directory's own config
    assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 0
    assert fake_stages == []


def test_a_new_time_or_memory_limit_keeps_the_run_and_its_cache(tmp_path, fake_stages):
    """The time and memory limits change no result: a run given other ones is not another
    run's, no stage runs again, and its config.toml holds the new limits (a loading stopped
    by a limit then goes on from its checkpoint with --resume)."""
    run = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 0
    fake_stages.clear()
    assert cli.main(["run", "--out", str(run), "--set", "loading.timeout_s=20000",
                     "--set", "loading.silence_timeout_s=900",
                     "--set", "loading.memory_share=0.7",
                     "--set", "probe.timeout_s=100"]) == 0
    assert fake_stages == []
    text = (run / "config.toml").read_text()
    assert "timeout_s = 20000.0" in text and "silence_timeout_s = 900.0" in text
    assert "timeout_s = 100.0" in text and "memory_share = 0.7" in text
    # a setting that changes results is still another run's
    assert cli.main(["run", "--out", str(run), "--set", "loading.tolerance=1e-7"]) == 2


def test_report_and_probe_never_rewrite_the_config(tmp_path, fake_stages, capsys):
    run = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", "--out", str(run)]) == 0
    text = (run / "config.toml").read_text()
    mtime = (run / "config.toml").stat().st_mtime_ns
    assert cli.main(["report", "--preset", "paper", "--out", str(run)]) == 2
    assert cli.main(["probe", "--preset", "paper", "--out", str(run)]) == 2
    assert "another configuration" in capsys.readouterr().err
    assert cli.main(["report", "--out", str(run)]) == 0
    assert (run / "config.toml").read_text() == text
    assert (run / "config.toml").stat().st_mtime_ns == mtime


@pytest.mark.parametrize("command", ["report", "probe", "load"])
def test_a_command_that_needs_a_run_creates_nothing_elsewhere(tmp_path, command, capsys,
                                                               fake_stages):
    typo = tmp_path / "typo"
    assert cli.main([command, "--out", str(typo)]) == 2
    assert "not a cemgran run: no such directory" in capsys.readouterr().err
    assert not typo.exists()
    typo.mkdir()
    assert cli.main([command, "--out", str(typo)]) == 2
    assert "not a cemgran run: no config.toml" in capsys.readouterr().err
    assert list(typo.iterdir()) == []


def test_the_default_preset_is_small(capsys):
    assert cli.main(["config"]) == 0
    assert 'name = "small"' in capsys.readouterr().out
    assert load_config().name == "small"


# ----------------------------------------------------------------------------- the cache


def test_a_truncated_output_makes_its_stage_run_again(tmp_path, fake_stages):
    run = tmp_path / "run"
    cfg = load_config("small")
    pipeline.run_pipeline(cfg, run, reporter=Reporter(run / "log", stream=None))
    fake_stages.clear()
    h5 = run / "loading.h5"
    h5.write_bytes(h5.read_bytes()[:100])
    status = pipeline.run_pipeline(cfg, run, reporter=Reporter(run / "log", stream=None))
    assert status["pack"] == status["mesh"] == "cached"
    assert status["load"] == "ran" and fake_stages[0] == "load"
    assert "loading.h5 has changed size" in (run / "log").read_text()


def test_an_output_of_the_same_size_but_other_content_is_seen(tmp_path, fake_stages):
    run = tmp_path / "run"
    cfg = load_config("small")
    pipeline.run_pipeline(cfg, run, reporter=Reporter(run / "log", stream=None))
    fake_stages.clear()
    probe = run / "probes" / "initial-1.5-y" / "probe.h5"
    probe.write_text(probe.read_text().replace("p", "q", 1))
    status = pipeline.run_pipeline(cfg, run, reporter=Reporter(run / "log", stream=None))
    assert status["load"] == "cached" and status["probe"] == "ran"
    assert "probe.h5 has changed content" in (run / "log").read_text()


# ----------------------------------------------------------------------------- validation


def leaf_keys() -> list[tuple[str, object]]:
    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from walk(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v
    return list(walk(to_dict(RunConfig())))


def with_key(key: str, value) -> RunConfig:
    """`small` with one key set as a TOML file would set it."""
    from cemgran.config import from_dict, merge_tables, validate

    base = to_dict(load_config("small"))
    head, *rest = key.split(".")
    patch = {head: value} if not rest else {head: {rest[0]: value}}
    merge_tables(base, patch)
    return validate(from_dict(RunConfig, base))


NOT_SIZES = {"packing.seed"}     # any 64-bit value is a seed
BAD_FOR_EVERY_KEY = [{"a": 1}, "not-a-valid-value\n"]
BAD_NUMBERS = [float("nan"), float("inf"), -float("inf"), 1e300, "3", True]


@pytest.mark.parametrize("key,default", leaf_keys(), ids=[k for k, _ in leaf_keys()])
def test_every_key_refuses_wrong_types_non_finite_and_huge_values(key, default):
    """A clear ConfigError naming the key, never a late or silent failure."""
    element = default[0] if isinstance(default, list) and default else default
    numeric = isinstance(element, (int, float)) and not isinstance(element, bool)
    if isinstance(default, list) and not default:
        element = "x"       # an empty tuple of strings (probe.states)
    bad = list(BAD_FOR_EVERY_KEY)
    if numeric:
        # a list is a tuple key's own form: a list of lists is not
        bad += BAD_NUMBERS + ([[[1.0]]] if isinstance(default, list) else [[1, 2]])
        if isinstance(element, int):
            bad += [2**64, 3.5]
    elif isinstance(element, bool):
        bad += [1, 0, [False], "true"]
    for value in bad:
        with pytest.raises(ConfigError) as err:
            with_key(key, value)
        assert err.value.key.split(".")[-1] == key.split(".")[-1] or \
            err.value.key.split(".")[0] == key.split(".")[0], (key, value, err.value)
    if numeric:
        # negative, zero and huge-but-finite values: an error or a valid run, nothing else
        for value in (-1, 0, 10**12, -10**12):
            try:
                with_key(key, value if isinstance(element, int) else float(value))
            except ConfigError:
                pass
        # every size-like value has an upper bound: 1e12 is beyond all (a seed is no size)
        huge = 10**30 if key in NOT_SIZES else 10**12
        with pytest.raises(ConfigError):
            with_key(key, huge if isinstance(element, int) else float(huge))


@pytest.mark.parametrize("text,key", [
    ("packing.seed=true", "packing.seed"), ("packing.seed=-1", "packing.seed"),
    ("packing.seed=18446744073709551617", "packing.seed"),
    ("bonds.damage=[0]", "bonds.damage"),
    ("packing.wall_contact_gap=inf", "packing.wall_contact_gap"),
    ("probe.duration_us=inf", "probe.duration_us"),
    ("probe.n_receivers=100000000", "probe.n_receivers"),
    ("mesh.h_wave=0.0001", "mesh.h_wave"),
])
def test_values_once_coerced_or_accepted_late_are_refused_early(text, key):
    with pytest.raises(ConfigError, match=re.escape(key)):
        load_config("small", overrides=[text])


def test_a_size_error_states_the_memory_estimate():
    with pytest.raises(ConfigError, match=r"GiB.*this machine") as err:
        load_config("small", overrides=["mesh.h_fine=0.0005"])
    assert err.value.key == "mesh.h_fine"


def test_a_bad_command_line_value_is_refused_before_any_work(tmp_path, fake_stages, capsys):
    out = tmp_path / "new"
    assert cli.main(["run", "--out", str(out), "--set", "probe.duration_us=inf"]) == 2
    assert not out.exists() and fake_stages == []
    assert cli.main(["run", "--preset", "small", "--out", str(tmp_path / "r")]) == 0
    assert cli.main(["probe", "--out", str(tmp_path / "r"), "--frequency", "1e6"]) == 2
    assert "probe.frequencies_MHz" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["run", "--out", str(out), "--jobs", "0"])


def test_the_resume_hint_is_a_command_a_shell_reads_back_exactly(tmp_path, fake_stages,
                                                                 monkeypatch):
    import shlex

    def broken(cfg, out, **kw):
        raise RuntimeError("step 12 did not converge")

    monkeypatch.setattr(pipeline, "_stage_function",
                        lambda name: broken if name == "load" else
                        (lambda cfg, out, **kw: [(out / o).parent.mkdir(parents=True,
                                                                         exist_ok=True)
                                                 or (out / o).write_text(name)
                                                 for s in pipeline.STAGES if s.name == name
                                                 for o in s.outputs]))
    out = tmp_path / "a b; rm -rf ~ 'x'"
    with pytest.raises(pipeline.StageError) as err:
        pipeline.run_pipeline(load_config("small"), out,
                              reporter=Reporter(tmp_path / "log", stream=None))
    hint = str(err.value).split("resume with: ", 1)[1]
    assert shlex.split(hint) == ["cemgran", "run", "--out", str(out), "--resume"]
