"""The cemgran command: config printing, overrides, clear errors."""

import subprocess
import sys

import pytest

from cemgran.cli import main, make_parser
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


def _coda(t_us, seed=3):
    import numpy as np

    rng = np.random.default_rng(seed)
    out = np.zeros_like(t_us)
    for f, ph in zip(rng.uniform(1.0, 2.0, 30), rng.uniform(0, 6.28, 30)):
        out += np.sin(2 * np.pi * f * t_us + ph)
    return out * np.exp(-t_us / 20)


def test_dvv_command_recovers_a_known_stretch(tmp_path, capsys):
    import json

    import numpy as np
    from obspy import Stream, Trace, UTCDateTime

    from cemgran.traces import write_asdf_like

    fs_hz = 25e6
    t_us = np.arange(0, 40, 1e6 / fs_hz)
    eps = 3e-3                                  # current medium 0.3 % faster
    paths = []
    for name, data in (("ref", _coda(t_us)), ("cur", _coda(t_us * (1 + eps)))):
        tr = Trace(data=data, header={"sampling_rate": fs_hz, "starttime": UTCDateTime(0),
                                      "station": name.upper()})
        paths.append(write_asdf_like(Stream([tr]), tmp_path / f"{name}.h5"))
    assert main(["dvv", str(paths[0]), str(paths[1]), "--method", "stretching", "--json",
                 "--units", "us", "--tmin", "2", "--tmax", "38"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["dvv"] == pytest.approx(eps, abs=1e-5)
    assert out["cc"] > 0.99 and out["error"] > 0
    assert main(["dvv", str(paths[0]), str(paths[1]), "--method", "mwcs", "--units", "us",
                 "--fmin", "1.0", "--fmax", "2.0", "--window", "4", "--step", "1",
                 "--tmin", "2", "--tmax", "38"]) == 0
    line = capsys.readouterr().out
    assert line.startswith("dv/v = +0.3")


def test_dvv_command_rejects_mismatched_rates(tmp_path, capsys):
    import numpy as np
    from obspy import Stream, Trace

    from cemgran.traces import write_asdf_like

    a = write_asdf_like(Stream([Trace(np.ones(100), {"sampling_rate": 1e6})]), tmp_path / "a.h5")
    b = write_asdf_like(Stream([Trace(np.ones(100), {"sampling_rate": 2e6})]), tmp_path / "b.h5")
    assert main(["dvv", str(a), str(b)]) == 1
    assert "different sampling rates" in capsys.readouterr().err


def test_render_writes_runnable_programs_with_libraries(tmp_path, capsys):
    from cemgran.meshing import mesh_stage

    cfg = load_config("block")
    (tmp_path / "config.toml").write_text(cfg.to_toml())
    mesh_stage(cfg, tmp_path)
    for template, out in (("quasistatic.edp.j2", tmp_path / "loading" / "quasistatic.edp"),
                          ("wave.edp.j2", tmp_path / "probes" / "w" / "wave.edp")):
        assert main(["render", template, "--out", str(out), "--run-dir", str(tmp_path)]) == 0
        assert out.is_file() and (out.parent / "freefem++.pref").is_file()
        text = out.read_text()
        from cemgran.freefem import EDP_DIR

        libs = [line.split('"')[1] for line in text.splitlines()
                if line.startswith("include") and ".idp" in line]
        own = [lib for lib in libs if (EDP_DIR / lib).is_file()]   # not FreeFEM's getARGV
        assert own, "the program includes the project's macro libraries"
        for lib in own:
            assert (out.parent / lib).read_text() == (EDP_DIR / lib).read_text()
        assert "FreeFem++ -nw" in capsys.readouterr().out
    assert main(["render", "nope.edp.j2", "--out", str(tmp_path / "x.edp")]) == 2


def test_render_reads_the_run_directorys_config_and_wants_a_file(tmp_path, capsys):
    from cemgran.meshing import mesh_stage

    run = tmp_path / "run"
    cfg = load_config("block", overrides=["loading.n_steps=77"])
    run.mkdir()
    (run / "config.toml").write_text(cfg.to_toml())
    mesh_stage(cfg, run)
    out = tmp_path / "elsewhere" / "quasistatic.edp"
    # no --config: the run directory's config.toml (not one beside the program)
    assert main(["render", "quasistatic.edp.j2", "--out", str(out), "--run-dir", str(run)]) == 0
    assert "int nSteps = 77;" in out.read_text()
    # a directory for --out is refused with the file it wants
    assert main(["render", "quasistatic.edp.j2", "--out", str(run), "--run-dir", str(run)]) == 2
    assert "quasistatic.edp" in capsys.readouterr().err


def test_probe_takes_a_polarisation_and_refuses_others(capsys):
    args = make_parser().parse_args(["probe", "--out", "r", "--polarisation", "S"])
    assert args.polarisation == "S"
    assert make_parser().parse_args(["probe", "--out", "r"]).polarisation is None
    with pytest.raises(SystemExit) as err:
        make_parser().parse_args(["probe", "--out", "r", "--polarisation", "Q"])
    assert err.value.code == 2 and "--polarisation" in capsys.readouterr().err
