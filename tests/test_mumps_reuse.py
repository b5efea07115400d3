"""The project's FreeFEM plugin ``edp/plugin/cemgran_mumps.cpp`` (solver MUMPSREUSE).

``edp/verify_mumps_reuse.edp`` solves unsymmetric P2 systems with it and with FreeFEM's
own MUMPS_seq: fresh, with new values in the same matrix, after mesh moves, with other
entries, a matrix whose factors another replaced, and a symmetric one. The build helpers
of :mod:`cemgran.freefem` are tested without FreeFEM.
"""

import os
import shutil

import pytest

from cemgran import freefem
from cemgran.freefem import EDP_DIR, FreeFemError, run, write_pref

freefem_only = pytest.mark.skipif(shutil.which("FreeFem++") is None,
                                  reason="FreeFem++ is not installed")


def _program(tmp_path):
    shutil.copy(EDP_DIR / "verify_mumps_reuse.edp", tmp_path / "verify_mumps_reuse.edp")
    write_pref(tmp_path)
    return tmp_path / "verify_mumps_reuse.edp"


@pytest.fixture(scope="module")
def checks(tmp_path_factory):
    d = tmp_path_factory.mktemp("mumps_reuse")
    run(_program(d), args=["-out", "out.txt"], timeout=300)
    out = {}
    for line in (d / "out.txt").read_text().splitlines():
        name, value = line.split()
        out[name] = float(value)
    return out


@freefem_only
@pytest.mark.freefem
def test_solutions_equal_mumps_seq(checks):
    for name in ("same_err", "values_err", "moved_err", "pattern_err", "back_err", "sym_err"):
        assert checks[name] < 1e-10, (name, checks[name])
    assert checks["resid"] < 1e-9


@freefem_only
@pytest.mark.freefem
def test_one_analysis_while_the_entries_stay_the_same(checks):
    # 7 factorisations: a fresh matrix, 3 new values in the same matrix, 3 after mesh moves.
    assert checks["factor_same"] == 7
    assert checks["analyses_same"] == 1
    # Other entries are analysed; the first matrix, its factors replaced, is factorised
    # (and so analysed) again before its solve.
    assert checks["analyses_pattern"] == 2
    assert checks["analyses_back"] == 3
    assert checks["factor_back"] == 9


@freefem_only
@pytest.mark.freefem
def test_a_failed_factorisation_stops_the_program(tmp_path):
    with pytest.raises(FreeFemError) as err:
        run(_program(tmp_path), args=["-singular", "1", "-out", "s.txt"], timeout=120)
    assert "MUMPSREUSE" in err.value.message
    assert "singular_solved" not in (tmp_path / "s.txt").read_text()


def test_programs_name_the_plugins_they_load():
    text = 'load "MUMPS_seq"\nload "cemgran_mumps"\n  load "gmsh"\n'
    assert freefem.project_plugins(text) == ["cemgran_mumps"]
    assert freefem.project_plugins('load "MUMPS_seq"\n') == []
    # mechanics.idp loads it, so every loading program gets it beside it.
    assert freefem.project_plugins((EDP_DIR / "mechanics.idp").read_text()) == ["cemgran_mumps"]


def test_build_without_ff_cxx_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setattr(freefem, "PLUGIN_BUILD_DIR", tmp_path / "build")
    monkeypatch.setattr(freefem.shutil, "which", lambda name: None)
    with pytest.raises(freefem.PluginBuildError, match="libmumps-seq-dev"):
        freefem.build_plugin("cemgran_mumps")


def test_a_stale_build_is_rebuilt_and_a_compile_error_is_reported(tmp_path, monkeypatch):
    src_dir = tmp_path / "src"
    src_dir.mkdir()
    (src_dir / "broken.cpp").write_text("// cemgran-build: -DX\nthis is not C++\n")
    monkeypatch.setattr(freefem, "PLUGIN_SOURCE_DIR", src_dir)
    monkeypatch.setattr(freefem, "PLUGIN_BUILD_DIR", tmp_path / "build")
    calls = []

    def fake_run(cmd, cwd, **kw):
        calls.append(cmd)
        if "-DX" in cmd and (cwd / "broken.cpp").read_text().startswith("// ok"):
            (cwd / "broken.so").write_text("built")
            return type("P", (), {"returncode": 0, "stdout": "", "stderr": ""})()
        return type("P", (), {"returncode": 1, "stdout": "", "stderr": "broken.cpp:2: error: x"})()

    monkeypatch.setattr(freefem.shutil, "which", lambda name: "/usr/bin/ff-c++")
    monkeypatch.setattr(freefem.subprocess, "run", fake_run)
    with pytest.raises(freefem.PluginBuildError, match="error: x"):
        freefem.build_plugin("broken")
    assert calls[-1][1:] == ["broken.cpp", "-DX"]
    (src_dir / "broken.cpp").write_text("// ok\n// cemgran-build: -DX\n")
    lib = freefem.build_plugin("broken")
    assert lib.read_text() == "built"
    n = len(calls)
    assert freefem.build_plugin("broken") == lib and len(calls) == n   # up to date: kept
    os.utime(src_dir / "broken.cpp", (lib.stat().st_mtime + 10,) * 2)
    assert freefem.build_plugin("broken") == lib and len(calls) == n   # same source: kept
    (src_dir / "broken.cpp").write_text("// ok\n// cemgran-build: -DX\n// changed\n")
    assert freefem.build_plugin("broken") != lib
    assert len(calls) == n + 1                                         # new source: rebuilt
    dest = freefem.install_plugin("broken", tmp_path)
    assert dest.read_text() == "built"
