"""The examples run as a user would run them, and the package's entry points stay light."""

import subprocess
import sys

import pytest

from cemgran.freefem import ROOT

EXAMPLE = ROOT / "examples" / "quickstart.py"


def run_example(out, preset):
    proc = subprocess.run([sys.executable, str(EXAMPLE), str(out), preset],
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def check_output(out, text):
    assert "loading:" in text and "M0 =" in text and "stretching dv/v" in text
    for name in ("quickstart_curve.png", "quickstart_velocity.png"):
        assert (out / name).stat().st_size > 10_000      # a drawn figure, not an empty file


@pytest.mark.freefem
def test_the_quickstart_example_runs_on_the_block(tmp_path):
    out = tmp_path / "qs"
    check_output(out, run_example(out, "block"))


@pytest.mark.slow
@pytest.mark.freefem
def test_the_quickstart_example_runs_on_small(tmp_path):
    out = tmp_path / "qs"
    check_output(out, run_example(out, "small"))


@pytest.mark.parametrize("module", ["cemgran", "cemgran.packing", "cemgran.meshing",
                                    "cemgran.loading", "cemgran.dvv", "cemgran.api",
                                    "cemgran.pipeline", "cemgran.cli"])
def test_importing_numerics_or_the_api_loads_no_plotting(module):
    code = f"import sys, {module}; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_the_api_is_reachable_from_the_package():
    import cemgran

    assert callable(cemgran.run) and callable(cemgran.configure)
    assert cemgran.configure(**{"packing.seed": 4}).packing.seed == 4
    with pytest.raises(AttributeError):
        _ = cemgran.no_such_entry_point
