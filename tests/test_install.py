"""The built package carries its FreeFEM sources: a wheel, unpacked away from the checkout,
runs a whole pipeline."""

import os
import shutil
import subprocess
import sys
import zipfile

import pytest

from cemgran.freefem import ROOT


@pytest.fixture(scope="module")
def unpacked_wheel(tmp_path_factory):
    """The project's wheel (built with this environment's setuptools) unpacked in a folder.

    It is built from a copy of the sources without the checkout's ``build/``: setuptools
    reuses that folder, and a file deleted from the sources would still be in the wheel."""
    src = tmp_path_factory.mktemp("src") / "cemgran"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        "build", ".venv", ".git", "runs", "*.egg-info", "__pycache__", ".pytest_cache"))
    dist = tmp_path_factory.mktemp("dist")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                           "--no-build-isolation", "-q", "-w", str(dist), str(src)],
                          capture_output=True, text=True)
    if proc.returncode != 0 and "No module named pip" in proc.stderr:
        pytest.skip("pip is not available in this environment")
    assert proc.returncode == 0, proc.stderr
    (wheel,) = dist.glob("cemgran-*.whl")
    site = tmp_path_factory.mktemp("site")
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    return site


def test_the_wheel_holds_the_templates_libraries_and_plugin_sources(unpacked_wheel):
    pkg = unpacked_wheel / "cemgran"
    for name in ("quasistatic.edp.j2", "wave.edp.j2"):
        assert (pkg / "templates" / name).is_file()
    assert {p.name for p in (ROOT / "edp").glob("*.idp")} == \
        {p.name for p in (pkg / "edp").glob("*.idp")}
    assert {p.name for p in (ROOT / "edp" / "plugin").glob("*.cpp")} == \
        {p.name for p in (pkg / "edp" / "plugin").glob("*.cpp")}


@pytest.mark.freefem
def test_an_installed_package_runs_a_pipeline_outside_the_checkout(unpacked_wheel, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(unpacked_wheel),
               XDG_CACHE_HOME=str(tmp_path / "cache"))
    env.pop("CEMGRAN_BUILD_DIR", None)
    code = ("import sys, cemgran.freefem as f, cemgran.cli as c; "
            "print('PACKAGE', f.PACKAGE_DIR, f.TEMPLATE_DIR, f.PLUGIN_BUILD_DIR); "
            "sys.exit(c.main(sys.argv[1:]))")
    proc = subprocess.run([sys.executable, "-c", code, "run", "--preset", "block",
                           "--out", "run", "--set", "probe.n_receivers=20"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    where = next(line for line in proc.stdout.splitlines() if line.startswith("PACKAGE"))
    assert str(unpacked_wheel) in where and str(ROOT / "templates") not in where
    assert str(tmp_path / "cache") in where          # plugins built outside the package
    assert (tmp_path / "run" / "report" / "summary.json").is_file()
    assert list((tmp_path / "cache" / "cemgran" / "freefem").glob("cemgran_tangent-*.so"))
