"""The stored loading state a benchmark reads (shared by the benchmarks on run directories)."""

from __future__ import annotations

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
