"""FreeFEM runner: the pref fix, rendering, progress, errors with their line."""

import re
import shutil
import time
from pathlib import Path

import pytest

from cemgran import freefem

needs_freefem = pytest.mark.skipif(shutil.which("FreeFem++") is None, reason="no FreeFem++")


def test_edp_literals():
    assert freefem.edp_literal(1.5e-3) == "0.0015"
    assert freefem.edp_literal(3) == "3"
    assert freefem.edp_literal(True) == "true"
    assert freefem.edp_literal("a.msh") == '"a.msh"'
    assert freefem.edp_literal([1.0, 2.0]) == "[1.0, 2.0]"


def test_parse_progress():
    assert freefem.parse_progress("PROGRESS step=3 strain=1e-3") == {"step": "3",
                                                                     "strain": "1e-3"}
    assert freefem.parse_progress("something else") is None


def test_parse_error_compile_and_runtime():
    out = ("\n Error line number 3, in file bad.edp, before  token real\nsyntax error\n"
           "  current line = 2\nCompile error : syntax error\n")
    assert freefem.parse_error(out) == (3, "Compile error : syntax error")
    out = "  current line = 7\nExec error : exec assert\n   -- number :1\n"
    assert freefem.parse_error(out) == (7, "Exec error : exec assert")


@needs_freefem
@pytest.mark.freefem
def test_run_uses_the_pref_fix_and_streams_progress(tmp_path):
    # gmsh is a plugin: it only loads when the pref file fixes Debian's load path.
    prog = tmp_path / "p.edp"
    prog.write_text('load "gmsh"\nfor (int i = 1; i <= 3; i++) '
                    'cout << "PROGRESS step=" << i << " x=" << 0.5*i << endl;\n')
    seen = []
    freefem.run(prog, progress=seen.append)
    assert [s["step"] for s in seen] == ["1", "2", "3"]
    assert seen[-1]["x"] == "1.5"
    assert (tmp_path / "freefem++.pref").read_text() == freefem.PREF_TEXT


@needs_freefem
@pytest.mark.freefem
def test_freefem_runs_with_one_thread_and_the_projects_allocator_settings(tmp_path,
                                                                         monkeypatch):
    # an inherited setting (a Dask nanny's for its workers) does not replace the project's
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    prog = tmp_path / "p.edp"
    prog.write_text('exec("env > env.txt");\n')

    def environment_seen(**kw):
        freefem.run(prog, **kw)
        return dict(line.split("=", 1) for line in
                    (tmp_path / "env.txt").read_text().splitlines() if "=" in line)

    seen = environment_seen()
    assert seen["OMP_NUM_THREADS"] == "1"
    for key, value in freefem.MALLOC_ENV.items():
        assert seen[key] == value
    assert freefem.MALLOC_ENV["MALLOC_MMAP_MAX_"] == "0"
    # glibc's own behaviour on request, and a caller's value wins
    seen = environment_seen(env={"CEMGRAN_MALLOC": "system"})     # the environment as is
    assert "MALLOC_MMAP_MAX_" not in seen and seen["MALLOC_TRIM_THRESHOLD_"] == "65536"
    seen = environment_seen(env={"MALLOC_MMAP_MAX_": "7"})
    assert seen["MALLOC_MMAP_MAX_"] == "7"


@needs_freefem
@pytest.mark.freefem
def test_compile_error_names_program_and_line(tmp_path):
    prog = tmp_path / "bad.edp"
    prog.write_text("real a = 1;\nreal b = 2\nreal c = 3;\n")
    with pytest.raises(freefem.FreeFemError) as err:
        freefem.run(prog)
    e = err.value
    assert e.returncode == 1 and e.line == 3
    assert "syntax error" in e.message
    assert f"{prog.resolve()}:3" in str(e)
    assert prog.exists()  # the run directory is kept


@needs_freefem
@pytest.mark.freefem
def test_runtime_error_and_timeout(tmp_path):
    prog = tmp_path / "rt.edp"
    prog.write_text("real[int] a(3);\na[5] = 1;\n")
    with pytest.raises(freefem.FreeFemError) as err:
        freefem.run(prog)
    assert err.value.returncode == 8 and err.value.line == 2
    assert "Out of bound" in err.value.message
    slow = tmp_path / "slow.edp"
    slow.write_text("real s = 0; for (int i = 0; i < 2000000000; i++) s += i;\n")
    with pytest.raises(freefem.FreeFemError, match="timed out"):
        freefem.run(slow, timeout=1.0)


@needs_freefem
@pytest.mark.freefem
def test_a_silent_program_is_taken_for_hung_and_a_talking_one_is_not(tmp_path):
    """The silence limit counts from the last line printed, not from the start."""
    talking = tmp_path / "talking.edp"
    talking.write_text("real t0 = clock(), s = 0;\n"
                       "for (int k = 1; k <= 8; k++) {\n"
                       "  while (clock() - t0 < 0.5 * k) s += 1;\n"
                       "  cout << \"tick \" << k << endl; cout.flush;\n"
                       "}\n")
    t0 = time.monotonic()
    stats: dict = {}
    out = freefem.run(talking, timeout=120, silence_timeout=3.0, stats=stats)
    assert "tick 8" in out and time.monotonic() - t0 > 3.0     # ran past the limit
    assert 0.4 < stats["longest_silence_s"] < 3.0              # ticks 0.5 CPU-s apart
    silent = tmp_path / "silent.edp"
    silent.write_text('cout << "started" << endl; cout.flush;\n'
                      "real s = 0; for (int i = 0; i < 2000000000; i++) s += i;\n")
    t0 = time.monotonic()
    with pytest.raises(freefem.FreeFemError, match="printed nothing for 3 s") as err:
        freefem.run(silent, timeout=120, silence_timeout=3.0, stats=stats)
    assert err.value.returncode == 124 and "started" in err.value.tail
    assert stats["longest_silence_s"] >= 3.0
    assert time.monotonic() - t0 < 30


def test_render_copies_libraries_and_pref(tmp_path, monkeypatch):
    tpl = tmp_path / "templates"
    edp = tmp_path / "edp"
    tpl.mkdir()
    edp.mkdir()
    (edp / "lib.idp").write_text('include "inner.idp"\nmacro twice(a) (2*(a)) //\n')
    (edp / "inner.idp").write_text("real inner = 1;\n")
    (tpl / "t.edp.j2").write_text('include "lib.idp"\nreal E = {{ E | edp }};\n')
    monkeypatch.setattr(freefem, "TEMPLATE_DIR", tpl)
    monkeypatch.setattr(freefem, "EDP_DIR", edp)
    path, sha = freefem.render("t.edp.j2", tmp_path / "run" / "t.edp", E=3500.0)
    assert path.read_text() == 'include "lib.idp"\nreal E = 3500.0;\n'
    assert (path.parent / "lib.idp").exists() and (path.parent / "inner.idp").exists()
    assert (path.parent / "freefem++.pref").exists()
    _, sha2 = freefem.render("t.edp.j2", tmp_path / "run" / "t.edp", E=3600.0)
    assert sha != sha2
    import jinja2

    with pytest.raises(jinja2.UndefinedError):
        freefem.render("t.edp.j2", tmp_path / "run" / "t.edp")


@needs_freefem
@pytest.mark.freefem
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGKILL"])
def test_killing_cemgran_kills_the_running_program(tmp_path, signame):
    import os
    import signal
    import subprocess
    import sys
    import time

    slow = tmp_path / "slow.edp"
    slow.write_text('cout << "PROGRESS step=1" << endl; cout.flush;\n'
                    "real s = 0; for (int i = 0; i < 2000000000; i++) s += i;\n")
    code = ("from cemgran.cli import terminate_on_sigterm; terminate_on_sigterm(); "
            "from cemgran.freefem import run; "
            f"run({str(slow)!r}, progress=lambda f: print('started', flush=True))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "started"

    def freefem_running() -> bool:
        for pid in os.listdir("/proc"):
            if pid.isdigit():
                try:
                    if os.readlink(f"/proc/{pid}/cwd") == str(tmp_path):
                        return True
                except OSError:
                    continue
        return False

    assert freefem_running()
    proc.send_signal(getattr(signal, signame))
    assert proc.wait(timeout=20) != 0
    deadline = time.monotonic() + 10
    while freefem_running() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not freefem_running()


@needs_freefem
def test_blas_library_is_the_one_the_loader_takes_for_mumps(tmp_path):
    # With the reference BLAS's directory first on LD_LIBRARY_PATH the loader takes it;
    # without, the system's choice (OpenBLAS once `make install` has run).
    system = freefem.blas_library()
    assert system is not None and "libblas.so.3" in system
    ref_dirs = [p for p in ("/usr/lib/x86_64-linux-gnu/blas", "/usr/lib/aarch64-linux-gnu/blas")
                if Path(p, "libblas.so.3").exists()]
    if not ref_dirs:
        pytest.skip("Debian's reference BLAS is not installed")
    forced = freefem.blas_library({"LD_LIBRARY_PATH": ref_dirs[0]})
    assert forced.startswith(ref_dirs[0] + "/")
    assert "openblas" in system, f"FreeFEM's MUMPS runs on {system}: run `make install`"


def test_the_run_log_warns_about_the_reference_blas(tmp_path, monkeypatch):
    from cemgran import pipeline
    from cemgran.progress import Reporter

    for lib, warned in (("/usr/lib/x86_64-linux-gnu/blas/libblas.so.3.11.0", True),
                        ("/usr/lib/x86_64-linux-gnu/openblas-serial/libblas.so.3", False)):
        monkeypatch.setattr(freefem, "blas_library", lambda lib=lib: lib)
        log = tmp_path / f"{warned}.log"
        pipeline._report_blas(Reporter(log, stream=None))
        text = log.read_text()
        assert lib in text
        assert ("WARNING" in text and "libopenblas0-serial" in text) == warned


@needs_freefem
@pytest.mark.freefem
def test_a_program_past_its_memory_limit_is_stopped_and_says_how_much_it_held(tmp_path):
    """A program that keeps 400 MB resident is stopped at a 150-MiB limit, and one that
    stays below its limit runs to its end and reports its peak."""
    hungry = tmp_path / "hungry.edp"
    # 5e7 reals touched (400 MB), then held for 30 CPU-s
    hungry.write_text("real[int] a(50000000); a = 1;\n"
                      'cout << "allocated" << endl; cout.flush;\n'
                      "real t0 = clock(), s = 0; while (clock() - t0 < 30) s += a[1];\n")
    stats: dict = {}
    t0 = time.monotonic()
    with pytest.raises(freefem.FreeFemError, match=r"more than its limit of 0\.15 GiB") as err:
        freefem.run(hungry, timeout=120, stats=stats, memory_limit_mib=150)
    # what it held when the watcher looked: past the limit, at most the 400 MB it touches
    # (on a busy machine the watcher can catch it just past the limit)
    held = float(re.search(r"held (\d+\.\d\d) GiB resident", str(err.value)).group(1))
    assert 150 / 1024 <= held + 0.005 and held <= 0.4
    assert err.value.returncode == freefem.EXIT_MEMORY_LIMIT
    assert "memory limit" in str(err.value)
    assert 150 < stats["peak_resident_mib"] < 500
    assert time.monotonic() - t0 < 25           # stopped, not left to its 30 s
    small = tmp_path / "small.edp"
    small.write_text("real[int] a(5000000); a = 1;\n"
                     "real t0 = clock(), s = 0; while (clock() - t0 < 3) s += a[1];\n"
                     'cout << "end" << endl;\n')
    assert "end" in freefem.run(small, timeout=120, stats=stats, memory_limit_mib=1000)
    assert 40 < stats["peak_resident_mib"] < 1000   # its 40 MB array, read while it ran
