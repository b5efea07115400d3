"""Benchmark of a probe's checkpoints: what writing them costs in the time loop.

A probe's time loop writes its state (u, v, a, in text with 17 digits) every
``checkpoint_every`` steps, so that a probe stopped by a kill goes on from the last one
(``cemgran.probing.run_wave``); by default once a minute of the loop's CPU. This runs
the same probe without checkpoints and with one every ``--every`` steps, interleaved
(none, some, none, ...), each in a fresh FreeFEM process, on a glass rectangle 30 x 10 mm
whose P2 dofs are those of the ``paper`` preset's 1.5 MHz probes (550k), and prints the
CPU of the time loop (FreeFEM's clock()), the medians, the cost of one checkpoint, what
one a minute adds to the loop, and whether the traces are the same.

Usage::

    .venv/bin/python benchmarks/bench_probe_checkpoint.py               # 550k dofs, 200 steps
    .venv/bin/python benchmarks/bench_probe_checkpoint.py --n 40 --steps 60 --repeats 1

Prints a table; not a pass/fail test.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import numpy as np

from cemgran.config import preset
from cemgran.freefem import run
from cemgran.probing import CHECKPOINT_SECONDS, WaveMaterials, run_wave


def rectangle(work: Path, n: int) -> Path:
    """A glass rectangle 30 x 10 mm of 3n x n squares cut in two (labels 1-4)."""
    prog = work / "rect.edp"
    prog.write_text(f"mesh Th = square({3 * n}, {n}, [30. * x, 10. * y]);\n"
                    "Th = change(Th, fregion = 1);\n"
                    'savemesh(Th, "rect.msh");\n')
    run(prog)
    return work / "rect.msh"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=151, help="squares across the 10 mm (151: 550k dofs)")
    ap.add_argument("--steps", type=int, default=200,
                    help="time steps of each probe (200: the pulse reaches the receivers)")
    ap.add_argument("--every", type=int, default=20, help="steps between checkpoints")
    ap.add_argument("--repeats", type=int, default=2, help="probes of each kind")
    args = ap.parse_args(argv)
    every = args.every
    mats = WaveMaterials.from_config(preset("paper"))
    loops: dict[int, list[float]] = {0: [], every: []}
    traces: dict[int, np.ndarray] = {}
    with tempfile.TemporaryDirectory(prefix="bench_ckpt_") as tmp:
        work = Path(tmp)
        mesh = rectangle(work, args.n)
        print(f"{'checkpoint_every':>16} {'ndof':>8} {'loop CPU-s':>11} {'step CPU-s':>11}")
        for r in range(args.repeats):
            for k in (0, every):
                res = run_wave(work / f"p{k}-{r}", mesh, materials=mats, frequency_MHz=1.5,
                               direction="y", nsteps=args.steps, n_receivers=1000,
                               checkpoint_every=k, checkpoint_seconds=0.0)
                loops[k].append(res.summary["loop_s"])
                traces.setdefault(k, res.traces)
                print(f"{k:>16} {res.summary['ndof']:>8} {res.summary['loop_s']:>11.2f} "
                      f"{res.summary['step_s']:>11.4f}", flush=True)
    none, some = statistics.median(loops[0]), statistics.median(loops[every])
    written = (args.steps - 1) // every         # none after the last step
    print(f"median loop CPU: no checkpoints {none:.2f} s, one every {every} steps "
          f"({written} in all) {some:.2f} s: ratio {some / none:.3f}, "
          f"{(some - none) / max(1, written):.2f} s a checkpoint")
    one = (some - none) / max(1, written)
    print(f"one every {CHECKPOINT_SECONDS:g} s of the loop (the default): "
          f"+{100 * one / CHECKPOINT_SECONDS:.2f} % of its CPU")
    # two probes without checkpoints differ too, at 1e-11 of the traces before the pulse
    # arrives (values of 1e-55 MPa, rounding noise): compare against the largest value
    diff = np.abs(traces[0] - traces[every]).max() / np.abs(traces[0]).max()
    print(f"traces with and without checkpoints: largest difference {diff:.1e} of the "
          f"largest value")


if __name__ == "__main__":
    main()
