"""Benchmark of the BLAS under FreeFEM's MUMPS: Debian's reference BLAS against OpenBLAS.

MUMPS spends its factorisation in dense BLAS-3 kernels on the frontal matrices, and
FreeFEM loads whatever ``libblas.so.3`` the system points to. Debian's default is the
reference BLAS (``libblas3``); ``make install`` adds ``libopenblas0-serial``, one thread
per process, as the project runs one FreeFEM process per core. This runs the same jobs
under both, interleaved (reference, OpenBLAS, reference, ...), each in a fresh FreeFEM
process; the reference BLAS is chosen by putting its directory first on
``LD_LIBRARY_PATH``. It prints the wall time of each job, the medians and their ratio,
and how far the results of the two BLAS differ:

- ``factorise``: assemble a P2 elasticity matrix on a 30 x 10 mm rectangle (about the
  size of the ``paper`` loading mesh), then factorise it and solve once with MUMPS;
- ``load``: the whole loading of a preset (``small`` by default), with its Newton
  iterations, plasticity, damage, re-meshes and contacts.

Usage::

    .venv/bin/python benchmarks/bench_blas.py                 # factorise + small loading
    .venv/bin/python benchmarks/bench_blas.py --repeats 3 --jobs factorise

Prints a table; not a pass/fail test.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import time
from pathlib import Path

import numpy as np

FACTORISE_EDP = """\
load "MUMPS_seq"
include "getARGV.idp"
int n = getARGV("-n", 170);
mesh Th = square(3 * n, n, [30. * x, 10. * y]);
fespace Vh(Th, [P2, P2]);
Vh [u, v], [w, s], [f1, f2] = [0., -1.];
real lambda = 30e3, mu = 25e3;    // MPa
macro epsV(u, v) [dx(u), dy(v), (dy(u) + dx(v)) / sqrt(2.)] //
macro divV(u, v) (dx(u) + dy(v)) //
varf elasticity([u, v], [w, s]) = int2d(Th)(lambda * divV(u, v) * divV(w, s)
    + 2. * mu * epsV(u, v)' * epsV(w, s)) + on(1, 3, u = 0., v = 0.);
matrix K = elasticity(Vh, Vh);
real t0 = clock();
set(K, solver = sparsesolver);
u[] = K^-1 * f1[];
cout << "RESULT ndof=" << Vh.ndof << " factor_solve_cpu=" << (clock() - t0)
     << " umax=" << u[].linfty << endl;
"""


def reference_blas_path() -> str:
    """``LD_LIBRARY_PATH`` that makes the loader take Debian's reference BLAS/LAPACK."""
    from cemgran.freefem import blas_library

    system = blas_library()
    if system is None:
        sys.exit("FreeFEM's MUMPS plugin is not installed: make install")
    libdir = Path(system).parents[1]                  # /usr/lib/<multiarch>
    libs = [libdir / "blas" / "libblas.so.3", libdir / "lapack" / "liblapack.so.3"]
    missing = [str(p) for p in libs if not p.exists()]
    if missing:
        sys.exit(f"the reference BLAS/LAPACK is not installed ({missing}): "
                 "apt-get install libblas3 liblapack3")
    return ":".join(str(p.parent) for p in libs)


def run_factorise(work: Path, env: dict, n: int) -> dict:
    """One factorisation job in a fresh FreeFEM process."""
    from cemgran.freefem import run

    work.mkdir(parents=True, exist_ok=True)
    prog = work / "factorise.edp"
    prog.write_text(FACTORISE_EDP)
    t0 = time.perf_counter()
    out = run(prog, ["-n", str(n)], env=env)
    wall = time.perf_counter() - t0
    m = re.search(r"RESULT ndof=(\d+) factor_solve_cpu=(\S+) umax=(\S+)", out)
    return {"wall_s": wall, "ndof": int(m.group(1)), "cpu_s": float(m.group(2)),
            "result": np.array([float(m.group(3))])}


def run_load(work: Path, env: dict, preset_name: str) -> dict:
    """One whole loading of ``preset_name`` in a fresh run directory."""
    from cemgran.config import preset
    from cemgran.loading import load_stage, read_curve
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    cfg = preset(preset_name)
    if not (work / "mesh" / "loading.msh").is_file():
        work.mkdir(parents=True, exist_ok=True)
        pack_stage(cfg, work)
        mesh_stage(cfg, work)
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)          # load_stage's FreeFEM inherits the environment
    try:
        t0 = time.perf_counter()
        load_stage(cfg, work)
        wall = time.perf_counter() - t0
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    curve = read_curve(work / "loading" / "curve.txt")
    return {"wall_s": wall, "ndof": int(curve["ndof"][-1]), "cpu_s": float(curve["wall_time"][-1]),
            "result": np.asarray(curve["stress"], dtype=float)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", default="factorise,load", help="factorise, load or both")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--n", type=int, default=170, help="factorise: cells across 10 mm")
    ap.add_argument("--preset", default="small", help="load: the preset to load")
    ap.add_argument("--dir", type=Path, default=Path("/tmp/cemgran-bench-blas"))
    a = ap.parse_args(argv)
    blas = {"reference": {"LD_LIBRARY_PATH": reference_blas_path()}, "system": {}}
    from cemgran.freefem import blas_library
    print(f"system BLAS: {blas_library()}")
    for job in a.jobs.split(","):
        rows = {name: [] for name in blas}
        for r in range(a.repeats):
            for name, env in blas.items():
                work = a.dir / job / f"{name}-{r}"
                if job == "factorise":
                    rows[name].append(run_factorise(work, env, a.n))
                else:
                    rows[name].append(run_load(work, env, a.preset))
                print(f"  {job} {name} #{r}: wall {rows[name][-1]['wall_s']:.1f} s, "
                      f"FreeFEM CPU {rows[name][-1]['cpu_s']:.1f} s", flush=True)
        med = {n: statistics.median(x["wall_s"] for x in rows[n]) for n in rows}
        cpu = {n: statistics.median(x["cpu_s"] for x in rows[n]) for n in rows}
        ref, new = rows["reference"][0]["result"], rows["system"][0]["result"]
        diff = float(np.max(np.abs(ref - new)) / max(np.max(np.abs(ref)), 1e-300))
        print(f"{job} ({rows['system'][0]['ndof']} dofs): median wall reference "
              f"{med['reference']:.1f} s, system {med['system']:.1f} s, ratio "
              f"{med['reference'] / med['system']:.2f}; median FreeFEM CPU "
              f"{cpu['reference']:.1f} / {cpu['system']:.1f} s, ratio "
              f"{cpu['reference'] / cpu['system']:.2f}; results differ by {diff:.1e} "
              "(relative, max)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
