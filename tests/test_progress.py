"""Progress: a bar on a terminal, short lines elsewhere, the full solver lines in run.log,
-q and -v, and the library's log messages routed to the running reporter."""

import io
import logging
import re

import pytest

from cemgran import cli
from cemgran.progress import LOGGER, Reporter

COUNTERS = {"step": "3", "strain": "0.0006", "nt": "120", "ndof": "51234", "factor": "0.41",
            "cpu_update": "0.02"}


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def feed(rep: Reporter, n: int = 4) -> None:
    cb = rep.callback("load", "strain", 0.0024)
    for i in range(1, n + 1):
        cb({**COUNTERS, "step": str(i), "strain": f"{0.0006 * i:.4f}"})


def test_a_terminal_gets_a_bar_and_the_log_the_full_lines(tmp_path):
    pytest.importorskip("tqdm")
    term = Terminal()
    rep = Reporter(tmp_path / "run.log", stream=term, min_interval=0.0)
    assert rep.bar
    feed(rep)
    shown = term.getvalue()
    assert "load:" in shown and "100%|" in shown and "step=4" in shown and "left" in shown
    assert "ndof" not in shown and "factor" not in shown       # counters stay in the log
    log = (tmp_path / "run.log").read_text()
    assert log.count("ndof=51234") == 4 and "factor=0.41" in log


def test_a_pipe_gets_short_lines(tmp_path):
    out = io.StringIO()
    rep = Reporter(tmp_path / "run.log", stream=out, min_interval=0.0)
    assert not rep.bar
    feed(rep)
    lines = out.getvalue().splitlines()
    assert len(lines) == 4 and all("strain=" in ln and "%" in ln for ln in lines)
    assert not any("ndof" in ln for ln in lines)


def test_quiet_prints_only_warnings_and_verbose_everything(tmp_path):
    out = io.StringIO()
    rep = Reporter(tmp_path / "q.log", stream=out, min_interval=0.0, verbosity=0)
    rep.info("pack: running")
    feed(rep)
    rep.info("probe: WARNING something", logging.WARNING)
    assert out.getvalue().splitlines() == [out.getvalue().splitlines()[0]]
    assert "WARNING something" in out.getvalue()
    assert "pack: running" in (tmp_path / "q.log").read_text()
    out = io.StringIO()
    rep = Reporter(tmp_path / "v.log", stream=out, min_interval=0.0, verbosity=2)
    feed(rep)
    assert out.getvalue().count("ndof=51234") == 4


def test_the_library_logger_reaches_the_running_reporter(tmp_path):
    out = io.StringIO()
    with Reporter(tmp_path / "run.log", stream=out) as rep:
        LOGGER.info("mesh: 1234 triangles")
        assert rep.stream is out
    LOGGER.info("after the run: nowhere")
    assert "mesh: 1234 triangles" in out.getvalue()
    assert "mesh: 1234 triangles" in (tmp_path / "run.log").read_text()
    assert "after the run" not in (tmp_path / "run.log").read_text()


def test_the_command_line_takes_q_and_v_before_or_after_the_command():
    parser = cli.make_parser()
    assert parser.parse_args(["-q", "config"]).verbosity == "quiet"
    assert parser.parse_args(["config", "-v"]).verbosity == "verbose"
    assert parser.parse_args(["config"]).verbosity == "normal"
    with pytest.raises(SystemExit):
        parser.parse_args(["config", "-q", "-v"])


def test_every_command_shows_defaults_and_examples(capsys):
    for command in ("config", "pack", "mesh", "load", "probe", "dvv", "render", "run",
                    "report"):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        text = capsys.readouterr().out
        assert "examples:\n  cemgran " + command in text, command
    with pytest.raises(SystemExit):
        cli.main(["probe", "--help"])
    assert re.search(r"\(default:\s+all\)", capsys.readouterr().out)
