"""Where the time of a run went: stages, load steps by kind, the costliest steps.

    python benchmarks/time_budget.py RUN_DIR [--top 10]

Reads ``RUN_DIR/run.log`` (the pipeline's log: stage starts and ends, one line per load
step with its clock time), ``RUN_DIR/loading/curve.txt`` (CPU seconds and Newton
iterations per step) and ``RUN_DIR/loading/freefem.log`` (the loading program's cuts,
halvings, erosions and re-meshes, each said before the PROGRESS line of its step).
Works on a run still going. Prints tables; not a pass/fail test. A stage's start, end
and wall are those of its last attempt; "all of them" sums the attempts of a run
interrupted and resumed (a loading killed, then resumed from its checkpoint).

A step is "regular" when it had no cut, no halving, no erosion and no re-mesh. The wall
time of a step is the difference of the clock times of its line and the previous one in
``run.log`` (the probes beside the loading share the machine, so CPU and wall differ);
the log drops progress lines less than a second apart, and such a step's time goes to
the next one logged.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cemgran.loading import read_curve

CLOCK = re.compile(r"^\[(\d\d):(\d\d):(\d\d)\] (.*)$")
STAGE_RUN = re.compile(r"^(\w[\w ]*): running$")
STAGE_DONE = re.compile(r"^(\w[\w ]*): done in (.*)$")
LOAD_STEP = re.compile(r"^load: step=(\d+) ")
PROBE_AHEAD_DONE = re.compile(r"^probe ahead: (.*) done$")


@dataclass
class StepEvents:
    """What the loading program said about one load step before its PROGRESS line."""

    cuts: int = 0          # no convergence: the increment cut
    halvings: int = 0      # a move that would distort the mesh: the increment halved
    erosions: int = 0      # erosions of crushed cement (the last resort)
    remeshes: int = 0      # re-meshes for a distorted move
    retries: list[str] = field(default_factory=list)

    @property
    def regular(self) -> bool:
        return not (self.cuts or self.halvings or self.erosions or self.remeshes)

    def kind(self) -> str:
        if self.remeshes:
            return "re-meshed"
        if self.erosions:
            return "eroded"
        if self.halvings:
            return "halved (distortion)"
        if self.cuts:
            return "cut (no convergence)"
        return "regular"


def clock_lines(text: str) -> list[tuple[float, str]]:
    """``(seconds since the first line, message)`` of every stamped line of ``run.log``.

    The stamps are clock times of day: a stamp earlier than the one before it is taken as
    the next day (a run across midnight).
    """
    out, day, last = [], 0.0, None
    for line in text.splitlines():
        m = CLOCK.match(line)
        if not m:
            continue
        t = int(m[1]) * 3600 + int(m[2]) * 60 + int(m[3]) + day
        if last is not None and t < last - 1:
            day += 86400.0
            t += 86400.0
        last = t
        out.append((t, m[4]))
    if not out:
        return []
    t0 = out[0][0]
    return [(t - t0, msg) for t, msg in out]


def stage_spans(lines: list[tuple[float, str]]) -> dict[str, tuple[float, float | None]]:
    """``{stage: (start, end or None while running)}`` of each stage's last attempt, in
    seconds since the first line."""
    spans: dict[str, tuple[float, float | None]] = {}
    for t, msg in lines:
        if m := STAGE_RUN.match(msg):
            spans[m[1]] = (t, None)
        elif (m := STAGE_DONE.match(msg)) and m[1] in spans:
            spans[m[1]] = (spans[m[1]][0], t)
    return spans


def stage_attempts(lines: list[tuple[float, str]]) -> dict[str, list[float]]:
    """``{stage: [wall seconds of each attempt]}``: a resumed run's loading is the sum of
    its attempts. An attempt ends with its stage's ``done``, ``FAILED`` or ``interrupted``
    line; one killed without a word (``kill -9``) ends at the last line logged before the
    next invocation (its ``BLAS:`` line) or the end of the log. The last attempt of a
    stage still running counts up to the last line."""
    out: dict[str, list[float]] = {}
    open_: dict[str, float] = {}
    last = 0.0
    for t, msg in lines:
        if msg.startswith("BLAS:"):         # a new invocation: what was open was killed
            for name, t0 in open_.items():
                out.setdefault(name, []).append(last - t0)
            open_ = {}
        if m := STAGE_RUN.match(msg):
            open_[m[1]] = t
        else:
            name, _, rest = msg.partition(": ")
            if name in open_ and (rest.startswith(("done in", "FAILED", "interrupted"))):
                out.setdefault(name, []).append(t - open_.pop(name))
        last = t
    for name, t0 in open_.items():
        out.setdefault(name, []).append(last - t0)
    return out


def step_walls(lines: list[tuple[float, str]]) -> dict[int, float]:
    """Wall seconds of each load step: from the line before it (the stage start or the
    previous step) to its own line."""
    walls, prev = {}, None
    for t, msg in lines:
        if msg == "load: running":
            prev = t
        elif (m := LOAD_STEP.match(msg)) and prev is not None:
            walls[int(m[1])] = t - prev
            prev = t
    return walls


def step_events(freefem_log: str) -> dict[int, StepEvents]:
    """Cuts, halvings, erosions and re-meshes of each step, from the program's output.

    A message belongs to the step whose PROGRESS line comes next (erosion and re-mesh
    lines carry no step number).
    """
    events: dict[int, StepEvents] = {}
    pending = StepEvents()
    for line in freefem_log.splitlines():
        if line.startswith("PROGRESS step="):
            step = int(line.split("step=")[1].split()[0])
            events[step] = pending
            pending = StepEvents()
        elif line.startswith("WARNING step ") and "no convergence" in line:
            pending.cuts += 1
        elif line.startswith("WARNING step ") and "distort the mesh" in line:
            pending.halvings += 1
        elif line.startswith("WARNING erosion: removed "):
            pending.erosions += 1
        elif line.startswith("loading: nt="):
            pending = StepEvents()      # a resumed run: what its killed step said is gone
        elif line.startswith("remesh: distorted move"):
            pending.remeshes += 1
    return events


def budget(run_dir: Path) -> dict:
    """The figures of :func:`main`'s tables, as a dict (see the module docstring)."""
    log = (run_dir / "run.log").read_text() if (run_dir / "run.log").is_file() else ""
    lines = clock_lines(log)
    curve = read_curve(run_dir / "loading" / "curve.txt")
    ff = run_dir / "loading" / "freefem.log"
    events = step_events(ff.read_text(errors="replace")) if ff.is_file() else {}
    walls = step_walls(lines)
    steps = curve["step"].astype(int)
    cpu = np.diff(np.concatenate([[0.0], curve["wall_time"]]))
    # the program's clock starts again from 0 when a run is resumed
    cpu = np.where(cpu < 0, curve["wall_time"], cpu)
    rows = []
    for k, s in enumerate(steps):
        ev = events.get(int(s), StepEvents())
        rows.append({"step": int(s), "strain": float(curve["strain"][k]),
                     "cpu_s": float(cpu[k]), "wall_s": walls.get(int(s), float("nan")),
                     "iterations": int(curve["iterations"][k]), "ndof": int(curve["ndof"][k]),
                     "kind": ev.kind(), "cuts": ev.cuts, "halvings": ev.halvings,
                     "erosions": ev.erosions, "remeshes": ev.remeshes})
    kinds: dict[str, dict] = {}
    for r in rows:
        g = kinds.setdefault(r["kind"], {"steps": 0, "cpu_s": 0.0, "wall_s": 0.0,
                                         "iterations": 0})
        g["steps"] += 1
        g["cpu_s"] += r["cpu_s"]
        g["wall_s"] += 0.0 if np.isnan(r["wall_s"]) else r["wall_s"]
        g["iterations"] += r["iterations"]
    spans = stage_spans(lines)
    end = lines[-1][0] if lines else 0.0
    ahead = sum(1 for _, msg in lines if PROBE_AHEAD_DONE.match(msg))
    return {"stages": spans, "attempts": stage_attempts(lines), "elapsed_s": end,
            "rows": rows, "kinds": kinds, "probes_ahead_done": ahead}


def _hms(s: float | None) -> str:
    if s is None or np.isnan(s):
        return "-"
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--top", type=int, default=10, help="costliest steps to list")
    a = ap.parse_args(argv)
    if not (a.run_dir / "loading" / "curve.txt").is_file():
        print(f"{a.run_dir}: no loading/curve.txt (not a run directory, or the loading has "
              "not started)", file=sys.stderr)
        return 2
    b = budget(a.run_dir)
    if not b["rows"]:
        print(f"{a.run_dir}: the loading has not finished a step yet")
        return 0
    print(f"run {a.run_dir}: {_hms(b['elapsed_s'])} from the first line of run.log to the last")
    print(f"{'stage':>10s} {'start':>9s} {'end':>9s} {'wall':>9s} {'attempts':>8s} "
          f"{'all of them':>11s}")
    for name, (t0, t1) in b["stages"].items():
        tries = b["attempts"].get(name, [])
        print(f"{name:>10s} {_hms(t0):>9s} {_hms(t1):>9s} "
              f"{_hms(None if t1 is None else t1 - t0):>9s} {len(tries):>8d} "
              f"{_hms(sum(tries)):>11s}")
    print(f"probes made beside the loading: {b['probes_ahead_done']}")
    rows = b["rows"]
    cpu_total = sum(r["cpu_s"] for r in rows)
    print(f"\nloading: {len(rows)} steps to strain {rows[-1]['strain']:.5f}, "
          f"{cpu_total:.0f} CPU-s, median {np.median([r['cpu_s'] for r in rows]):.1f} CPU-s a step")
    print(f"{'kind':>22s} {'steps':>6s} {'CPU-s':>8s} {'share':>6s} {'wall':>9s} {'iters':>6s}")
    for kind, g in sorted(b["kinds"].items(), key=lambda kv: -kv[1]["cpu_s"]):
        print(f"{kind:>22s} {g['steps']:>6d} {g['cpu_s']:>8.0f} "
              f"{100 * g['cpu_s'] / max(cpu_total, 1e-9):>5.1f}% {_hms(g['wall_s']):>9s} "
              f"{g['iterations']:>6d}")
    print(f"\nthe {a.top} costliest steps (CPU):")
    print(f"{'step':>5s} {'strain':>8s} {'CPU-s':>7s} {'wall':>8s} {'iters':>6s} {'ndof':>7s} "
          f"{'cuts':>4s} {'halv':>4s} {'eros':>4s} {'rem':>3s}")
    for r in sorted(rows, key=lambda r: -r["cpu_s"])[: a.top]:
        print(f"{r['step']:>5d} {r['strain']:>8.5f} {r['cpu_s']:>7.0f} {_hms(r['wall_s']):>8s} "
              f"{r['iterations']:>6d} {r['ndof']:>7d} {r['cuts']:>4d} {r['halvings']:>4d} "
              f"{r['erosions']:>4d} {r['remeshes']:>3d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
