"""The cemgran command: config printing, overrides, clear errors."""

import subprocess
import sys

from cemgran.cli import main
from cemgran.config import load_config


def test_config_prints_full_toml(capsys):
    assert main(["config", "--preset", "small", "--set", "packing.seed=5"]) == 0
    out = capsys.readouterr().out
    assert "[packing]" in out and "seed = 5" in out and "[probe]" in out


def test_config_round_trip_through_file(tmp_path, capsys):
    main(["config", "--preset", "paper-x"])
    path = tmp_path / "c.toml"
    path.write_text(capsys.readouterr().out)
    assert load_config(None, path) == load_config("paper-x")


def test_bad_value_exits_2_with_key_value_range(capsys):
    assert main(["config", "--preset", "paper", "--set", "bonds.nu=0.7"]) == 2
    err = capsys.readouterr().err
    assert "bonds.nu = 0.7" in err and "< 0.5" in err


def test_stage_command_reads_the_run_directory_config(tmp_path, capsys):
    from cemgran.cli import build_config, make_parser

    (tmp_path / "config.toml").write_text(load_config("small").to_toml())
    args = make_parser().parse_args(["mesh", "--out", str(tmp_path)])
    assert build_config(args).name == "small"


def test_console_script_help():
    out = subprocess.run([sys.executable, "-m", "cemgran.cli", "--help"], capture_output=True,
                         text=True)
    assert out.returncode == 0
    for cmd in ("config", "pack", "mesh", "load", "probe", "dvv", "render", "run", "report"):
        assert cmd in out.stdout
