"""Benchmark of the loading stage: time per load step, total, dofs, factorisations,
Newton iterations, remeshes and peak memory, for the three iteration matrices
(consistent tangent reused across steps, full Newton, elastic stiffness), and for the
consistent tangent without the body-to-body contact (mode ``no-contact``), and for the
consistent tangent with FreeFEM's own forms instead of the project's plugin (mode
``varf``: the tangent, the displacement gradient and the internal force assembled by
FreeFEM every time, the loading program's ``-tangent-plugin 0``).

    python benchmarks/bench_loading.py [--preset small] [--steps 12] [--dir /tmp/bench]
    python benchmarks/bench_loading.py --modes consistent,no-contact --steps 40
    python benchmarks/bench_loading.py --modes consistent,varf --steps 40
    python benchmarks/bench_loading.py --summarise RUN_DIR   # figures of a finished / running run

Prints a table; not a pass/fail test.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from cemgran.config import preset, validate, with_value
from cemgran.loading import CURVE_COLUMNS, load_stage, read_curve


def summarise(run_dir: Path) -> dict:
    """Per-step figures from ``DIR/loading/curve.txt`` (works on a run still going)."""
    c = read_curve(run_dir / "loading" / "curve.txt")
    wall = np.diff(np.concatenate([[0.0], c["wall_time"]]))
    log = (run_dir / "loading" / "freefem.log")
    fac = None
    extra: dict = {}
    if log.is_file():
        lines = log.read_text().splitlines()
        for line in lines[::-1]:
            if line.startswith("PROGRESS") and "factor=" in line:
                fac = int(line.split("factor=")[1].split()[0])
                break
        # the program's last lines: CPU seconds by part, and its counts (a finished run)
        for tag in ("TIMING", "DONE"):
            last = next((ln for ln in lines[::-1] if ln.startswith(tag + " ")), None)
            if last:
                extra.update({f"{tag.lower()}_{k}": float(v) for k, v in
                              (kv.split("=", 1) for kv in last.split()[1:])})
    return {"steps": len(c["step"]), "strain": float(c["strain"][-1]),
            "cpu_per_step_median_s": float(statistics.median(wall)) if len(wall) else float("nan"),
            "cpu_total_s": float(c["wall_time"][-1]) if len(wall) else 0.0,
            "ndof": int(c["ndof"][-1]), "nt": int(c["nt"][-1]),
            "iterations_per_step": float(np.mean(c["iterations"])),
            "remeshes": int(c["remeshed"].sum()), "factorisations": fac,
            "body_contacts_max": float(np.nanmax(c["body_contacts"])) if len(wall) else 0.0,
            **extra}


def run_mode(cfg, root: Path, mode: str) -> dict:
    from cemgran.loading import LoadingIncomplete
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    tangent, options = mode, {}
    if mode == "no-contact":
        tangent, options = "consistent", {"body_contact": False}
    elif mode == "varf":
        tangent, options = "consistent", {"tangent_plugin": False}
    d = root / mode
    if not (d / "mesh" / "loading.msh").is_file():
        d.mkdir(parents=True, exist_ok=True)
        if cfg.packing.kind != "block":
            pack_stage(cfg, d)
        mesh_stage(cfg, d)
    t0 = time.perf_counter()
    try:
        load_stage(cfg, d, tangent=tangent, **options)
    except LoadingIncomplete as stop:       # a stop is a result here: its strain is shown
        print(f"{mode}: {stop}", file=sys.stderr)
    out = summarise(d)
    out["wall_total_s"] = time.perf_counter() - t0
    # ru_maxrss of the children (the FreeFEM process), KiB on Linux
    out["peak_rss_GiB"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--steps", type=int, default=12, help="load steps to run (of n_steps)")
    ap.add_argument("--dir", type=Path, default=Path("/tmp/cemgran-bench-loading"))
    ap.add_argument("--modes", default="consistent,newton,elastic")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--summarise", type=Path, help="only summarise an existing run directory")
    a = ap.parse_args(argv)
    if a.summarise:
        s = summarise(a.summarise)
        for k, v in s.items():
            print(f"{k:>24s}  {v}")
        return 0
    cfg = preset(a.preset)
    for text in a.overrides:
        k, v = text.split("=", 1)
        cfg = with_value(cfg, k, eval(v))  # noqa: S307 - a developer's command line
    inc = cfg.loading.final_strain / cfg.loading.n_steps
    n = min(a.steps, cfg.loading.n_steps)
    cfg = with_value(cfg, "loading.final_strain", inc * n)
    cfg = with_value(cfg, "loading.n_steps", n)
    cfg = with_value(cfg, "loading.states", (0.0, inc * n))
    cfg = validate(cfg)
    rows = {}
    for mode in a.modes.split(","):
        rows[mode] = run_mode(cfg, a.dir / a.preset, mode)
    keys = ["steps", "strain", "ndof", "nt", "iterations_per_step", "factorisations",
            "remeshes", "body_contacts_max", "cpu_per_step_median_s", "cpu_total_s",
            "wall_total_s", "peak_rss_GiB"]
    print(f"loading benchmark: preset {a.preset}, {n} steps to strain {inc * n:.4g}")
    print(f"{'':>24s}" + "".join(f"{m:>14s}" for m in rows))
    for k in keys:
        vals = [rows[m][k] for m in rows]
        print(f"{k:>24s}" + "".join(f"{v:>14.4g}" if isinstance(v, float) else f"{v!s:>14s}"
                                    for v in vals))
    _ = CURVE_COLUMNS
    return 0


if __name__ == "__main__":
    sys.exit(main())
