"""Benchmark of the loading's tangent refilled in place by the project's plugin
(``edp/plugin/cemgran_tangent.cpp``) against FreeFEM's varf, on the loading's own mesh.

Runs ``edp/verify_tangent.edp`` on ``RUN_DIR/mesh/loading.msh`` in ``--repeats`` fresh
FreeFEM processes, each assembling the P2 tangent (twelve P1dc coefficient fields)
``--assemblies`` times both ways, and prints the median CPU seconds of one varf, of one
refill (the coefficients packed and the int2d written), of the boundary terms (their varf
and tangentAdd), the ratio; then of the displacement gradient and of the internal force,
FreeFEM's way and the plugin's; and the differences that the verification program
measures.

Usage::

    .venv/bin/python benchmarks/bench_tangent.py RUN_DIR [--repeats 3] [--assemblies 2]

RUN_DIR is a run directory with ``mesh/loading.msh`` (``cemgran mesh --preset paper``).
Prints a table; not a pass/fail test.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
from pathlib import Path


def run_job(work: Path, mesh: Path, assemblies: int) -> dict[str, float]:
    """One process of ``verify_tangent.edp`` on ``mesh``; its ``name value`` lines."""
    from cemgran.freefem import EDP_DIR, run, write_pref

    work.mkdir(parents=True, exist_ok=True)
    for name in ("verify_tangent.edp", "tangent.idp", "mesh_file.idp"):
        shutil.copy(EDP_DIR / name, work / name)
    write_pref(work)
    run(work / "verify_tangent.edp",
        ["-mesh", str(mesh), "-repeat", str(assemblies), "-out", "out.txt"], timeout=1800)
    return {k: float(v) for k, v in
            (line.split() for line in (work / "out.txt").read_text().splitlines())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="a run directory with mesh/loading.msh")
    ap.add_argument("--repeats", type=int, default=3, help="FreeFEM processes")
    ap.add_argument("--assemblies", type=int, default=2,
                    help="assemblies each way per process (the last one is timed)")
    ap.add_argument("--dir", type=Path, default=Path("/tmp/cemgran-bench-tangent"))
    a = ap.parse_args(argv)
    mesh = (a.run_dir / "mesh" / "loading.msh").resolve()
    if not mesh.is_file():
        ap.error(f"{mesh} does not exist (run `cemgran mesh` first)")
    if a.repeats < 1 or a.assemblies < 1:
        ap.error("--repeats and --assemblies must be at least 1")
    jobs = []
    for r in range(a.repeats):
        out = run_job(a.dir / f"job-{r}", mesh, a.assemblies)
        jobs.append(out)
        print(f"  #{r}: varf {out['cpu_varf']:.3f}, refill {out['cpu_plugin']:.3f}, "
              f"boundary {out['cpu_boundary']:.3f} CPU-s", flush=True)
    med = {k: statistics.median(j[k] for j in jobs)
           for k in ("cpu_varf", "cpu_plugin", "cpu_boundary", "cpu_grad_freefem",
                     "cpu_grad_plugin", "cpu_internal_varf", "cpu_internal_plugin")}
    both = med["cpu_plugin"] + med["cpu_boundary"]
    print(f"{int(jobs[0]['nt'])} triangles, {a.repeats} processes (medians):")
    print(f"  FreeFEM varf {med['cpu_varf']:.3f} CPU-s; plugin refill {med['cpu_plugin']:.3f} "
          f"+ boundary terms {med['cpu_boundary']:.3f} = {both:.3f} CPU-s; "
          f"ratio {med['cpu_varf'] / both:.1f} "
          f"(refill alone {med['cpu_varf'] / med['cpu_plugin']:.1f})")
    print(f"  displacement gradient (4 P1dc fields): FreeFEM's interpolation "
          f"{med['cpu_grad_freefem']:.3f}, plugin {med['cpu_grad_plugin']:.4f} CPU-s; internal "
          f"force: varf {med['cpu_internal_varf']:.3f}, plugin {med['cpu_internal_plugin']:.4f}")
    print(f"  largest differences: matrix {max(j['assemble_err'] for j in jobs):.1e}, "
          f"after movemesh {max(j['moved_err'] for j in jobs):.1e} (relative to the "
          f"largest entry), gradient {max(j['grad_err'] for j in jobs):.1e}, internal "
          f"force {max(j['internal_err'] for j in jobs):.1e}; MUMPSREUSE analyses of the refills "
          f"{max(j['analyses_refill'] for j in jobs):.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
