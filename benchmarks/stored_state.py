"""The stored loading state a benchmark reads (shared by the benchmarks on run directories)."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path


def state_mesh(script: str, run_dir: Path | None, state: str) -> Path | None:
    """``RUN_DIR/loading/states/<state>/mesh.msh``, or None after saying why there is none.

    Without a run directory the benchmark has nothing to do (it says so on stdout); with
    one that lacks the state, the message goes to stderr.
    """
    if run_dir is None:
        print(f"{Path(script).name}: needs a run directory with loading states; skipped")
        return None
    mesh = run_dir / "loading" / "states" / state / "mesh.msh"
    if not mesh.is_file():
        print(f"no state mesh {mesh}", file=sys.stderr)
        return None
    return mesh


def state_parser(doc: str, state: str) -> argparse.ArgumentParser:
    """The arguments of a benchmark on a stored state: ``RUN_DIR`` (optional: without it
    there is nothing to do) and ``--state`` (default ``state``)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("run_dir", type=Path, nargs="?",
                    help="a paper-scale run directory (without one: nothing to do)")
    ap.add_argument("--state", default=state)
    return ap


def program_directory(work: Path, libraries: tuple[str, ...]) -> None:
    """Make ``work`` ready for a FreeFEM program that includes ``libraries`` of edp/."""
    from cemgran.freefem import EDP_DIR, write_pref

    for lib in libraries:
        shutil.copy(EDP_DIR / lib, work / lib)
    write_pref(work)


def parsed_state(script: str, ap: argparse.ArgumentParser, argv=None):
    """``(arguments, state mesh or None, exit code when there is none)`` of a benchmark
    made with :func:`state_parser`: 0 without a run directory, 2 when it lacks the state."""
    a = ap.parse_args(argv)
    return a, state_mesh(script, a.run_dir, a.state), 0 if a.run_dir is None else 2
