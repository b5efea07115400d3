"""Benchmark of the wave probing stage: sizes, factorisation, time per step, memory.

For each probe it prints the degrees of freedom, the number of steps, the factorisation
time (the first solve, done once), two figures FreeFEM measures itself with clock() (CPU
seconds): a lone back-substitution (best of three) and the mean time of a Newmark step
(matrix-vector product, back-substitution, receiver product, trace output), and their
ratio; then the wall time of the whole probe (re-mesh, assembly, factorisation, loop,
HDF5) and the peak resident memory of the FreeFEM process. Each probe runs in a fresh
worker process so that the peak memory is its own. On a shared machine the wall time
includes the waits for a core; the CPU figures do not.

Usage::

    .venv/bin/python benchmarks/bench_probe.py                       # block + small, quick
    .venv/bin/python benchmarks/bench_probe.py --preset paper --out runs/paper \\
        --frequencies 0.15 1.5                                       # the paper's targets
    .venv/bin/python benchmarks/bench_probe.py --preset small --jobs 2   # side-by-side speedup
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from cemgran.config import load_config
from cemgran.probing import probe_stage, read_probe

# Budgets of one probe of the ``paper`` sample: wall time, s, by frequency (MHz), and peak
# resident memory of its FreeFEM process, MiB; a probe past either is printed as a MISS.
TARGETS = {("paper", 0.15): 120.0, ("paper", 1.5): 600.0}
MEMORY_TARGET_MIB = 8 * 1024


def _prepare(cfg, out: Path) -> None:
    """Pack and mesh the run directory when its wave mesh is missing."""
    if (out / "mesh" / "wave.msh").is_file():
        return
    from cemgran.meshing import mesh_stage

    if cfg.packing.kind == "disks" and not (out / "packing.h5").is_file():
        from cemgran.packing import pack_stage

        pack_stage(cfg, out)
    mesh_stage(cfg, out)


def _one(args) -> dict:
    cfg, out, state, f, d, source = args
    t0 = time.perf_counter()
    tag = "" if source == "auto" else f"-{source}mesh"
    path = probe_stage(cfg, out, state, f, d, mesh_source=source, tag=tag)
    wall = time.perf_counter() - t0
    a = read_probe(path)["attrs"]
    return {"f": f, "dir": d, "source": source, "ndof": a["fem_ndof"],
            "steps": a["fem_nsteps"], "dt": a["dt_us"], "factor": a["fem_factor_s"],
            "solve": a["fem_solve_s"], "step": a["fem_step_s"], "wall": wall,
            "rss": a["peak_rss_MiB"], "remesh": a["fem_remesh_s"],
            "assemble": a["fem_assemble_s"], "path": str(path)}


def run_isolated(task) -> dict:
    """One probe in a fresh process (its own peak memory)."""
    with ProcessPoolExecutor(max_workers=1, max_tasks_per_child=1) as pool:
        return pool.submit(_one, task).result()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", action="append", help="presets (default: block and small)")
    p.add_argument("--out", type=Path, help="run directory (default runs/bench-<preset>)")
    p.add_argument("--set", action="append", default=[], help="config override key=value")
    p.add_argument("--frequencies", type=float, nargs="+", help="MHz (default: the preset's)")
    p.add_argument("--directions", nargs="+", default=["y"], choices=("x", "y"))
    p.add_argument("--mesh-source", nargs="+", default=["auto"],
                   choices=("auto", "loading", "state"), help="initial state from wave.msh "
                   "(auto), from an adaptmesh of loading.msh (loading: the mesh-noise bias) "
                   "or on loading.msh as it is (state: the default source of the runs)")
    p.add_argument("--jobs", type=int, default=1,
                   help="also time the probes side by side with this many workers")
    args = p.parse_args(argv)
    presets = args.preset or ["block", "small"]
    rows = []
    for name in presets:
        overrides = list(args.set)
        if name == "small" and not any(s.startswith("packing.n_bonds") for s in overrides):
            overrides.append("packing.n_bonds=45")   # what the small packing can hold
        cfg = load_config(name, overrides=overrides)
        out = args.out if args.out and len(presets) == 1 else Path(f"runs/bench-{name}")
        _prepare(cfg, out)
        freqs = args.frequencies or list(cfg.probe.frequencies_MHz)
        tasks = [(cfg, out, "initial", f, d, s) for f in freqs for d in args.directions
                 for s in args.mesh_source]
        t0 = time.perf_counter()
        res = [run_isolated(t) for t in tasks]
        serial = time.perf_counter() - t0
        for r in res:
            r["preset"] = name
            rows.append(r)
        if args.jobs > 1 and len(tasks) > 1:
            from cemgran.probing import probe_all  # noqa: F401 - same pool as the CLI

            t0 = time.perf_counter()
            with ProcessPoolExecutor(max_workers=args.jobs) as pool:
                list(pool.map(_one, tasks))
            side = time.perf_counter() - t0
            print(f"{name}: {len(tasks)} probes serial {serial:.1f} s, {args.jobs} side by "
                  f"side {side:.1f} s (speed-up {serial / side:.2f})")

    hdr = (f"{'preset':8s} {'f MHz':>6s} {'dir':>3s} {'mesh':>7s} {'dofs':>8s} {'steps':>6s} "
           f"{'dt µs':>7s} {'remesh s':>8s} {'factor s':>8s} {'solve s':>8s} {'step s':>8s} "
           f"{'step/solve':>10s} {'wall s':>7s} {'peak MiB':>8s} {'target':>8s}")
    print(hdr)
    print("-" * len(hdr))
    ok = True
    for r in rows:
        target = TARGETS.get((r["preset"], r["f"]))
        verdict = ""
        if target:
            good = r["wall"] <= target and r["rss"] <= MEMORY_TARGET_MIB
            ok &= good
            verdict = f"{'ok' if good else 'MISS'} {target:.0f}s"
        print(f"{r['preset']:8s} {r['f']:6g} {r['dir']:>3s} {r['source']:>7s} {r['ndof']:8d} "
              f"{r['steps']:6d} {r['dt']:7.4f} {r['remesh']:8.2f} {r['factor']:8.2f} "
              f"{r['solve']:8.4f} {r['step']:8.4f} {r['step'] / r['solve']:10.2f} "
              f"{r['wall']:7.1f} {r['rss']:8.0f} {verdict:>8s}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
