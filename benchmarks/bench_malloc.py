"""Benchmark of glibc's allocator under FreeFEM: its own thresholds against the project's.

The loading program assembles and factorises a new tangent several times a load step,
and MUMPS allocates and frees the factors (about a gigabyte on the ``paper`` mesh) each
time. With glibc's defaults a freed block that large goes back to the kernel (munmap, or
a trim of the heap) and the next factorisation page-faults it in again, zero-filled.
``cemgran.freefem.run`` therefore starts FreeFEM with ``MALLOC_MMAP_MAX_=0`` (no block
from mmap) and a trim threshold of a terabyte (``cemgran.freefem.MALLOC_ENV``), so that freed
memory stays in the process for the next factorisation; ``CEMGRAN_MALLOC=system`` keeps
glibc's own.

This runs the same job in fresh FreeFEM processes under both, interleaved (system,
project, system, ...): a P2 elasticity matrix of the ``paper`` loading mesh's size (a 30
x 10 mm rectangle), assembled, factorised and solved ``--factorisations`` times in one
process, as the Newton iterations of a load step do. It prints, for each variant, the
median CPU seconds of a factorisation and solve (the first of each process left out: it
also pays the first touch of the memory), of an assembly, the system time of the whole
process, its peak resident memory, and how far the solutions differ.

Usage::

    .venv/bin/python benchmarks/bench_malloc.py [--repeats 3] [--factorisations 4]

Prints a table; not a pass/fail test.
"""

from __future__ import annotations

import argparse
import re
import resource
import statistics
import sys
from pathlib import Path

import numpy as np

FACTORISE_EDP = """\
load "MUMPS_seq"
include "getARGV.idp"
int n = getARGV("-n", 170), nf = getARGV("-nf", 4);
mesh Th = square(3 * n, n, [30. * x, 10. * y]);
fespace Vh(Th, [P2, P2]);
Vh [u, v], [f1, f2] = [0., -1.];
real lambda = 30e3, mu = 25e3;    // MPa
macro epsV(u, v) [dx(u), dy(v), (dy(u) + dx(v)) / sqrt(2.)] //
macro divV(u, v) (dx(u) + dy(v)) //
varf elasticity([u, v], [w, s]) = int2d(Th, qft = qf2pT)(lambda * divV(u, v) * divV(w, s)
    + 2. * mu * epsV(u, v)' * epsV(w, s)) + on(1, 3, u = 0., v = 0.);
for (int k = 0; k < nf; ++k) {
  real t0 = clock();
  matrix K = elasticity(Vh, Vh);
  real t1 = clock();
  set(K, solver = sparsesolver);
  u[] = K^-1 * f1[];
  cout << "RESULT ndof=" << Vh.ndof << " assemble_cpu=" << t1 - t0 << " factor_solve_cpu="
       << clock() - t1 << " umax=" << u[].linfty << endl;
}
"""

VARIANTS = {"system": {"CEMGRAN_MALLOC": "system"}, "project": {}}


def run_job(work: Path, env: dict, n: int, nf: int) -> dict:
    """One process of ``nf`` assemblies and factorisations; its CPU figures."""
    from cemgran.freefem import run

    work.mkdir(parents=True, exist_ok=True)
    prog = work / "factorise.edp"
    prog.write_text(FACTORISE_EDP)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = run(prog, ["-n", str(n), "-nf", str(nf)], env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    rows = re.findall(r"RESULT ndof=(\d+) assemble_cpu=(\S+) factor_solve_cpu=(\S+) umax=(\S+)",
                      out)
    if len(rows) != nf:
        sys.exit(f"the job printed {len(rows)} results of {nf}:\n{out[-2000:]}")
    return {"ndof": int(rows[0][0]), "assemble": [float(r[1]) for r in rows],
            "factor": [float(r[2]) for r in rows], "umax": float(rows[-1][3]),
            "sys_s": after.ru_stime - before.ru_stime,
            "maxrss_mb": after.ru_maxrss / 1024.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="processes per variant")
    ap.add_argument("--factorisations", type=int, default=4, help="per process (>= 2)")
    ap.add_argument("--n", type=int, default=170, help="cells across 10 mm")
    ap.add_argument("--dir", type=Path, default=Path("/tmp/cemgran-bench-malloc"))
    a = ap.parse_args(argv)
    if a.factorisations < 2:
        ap.error("--factorisations must be at least 2 (the first is left out)")
    from cemgran.freefem import MALLOC_ENV
    print(f"project allocator settings: {MALLOC_ENV}")
    rows: dict[str, list[dict]] = {name: [] for name in VARIANTS}
    for r in range(a.repeats):
        for name, env in VARIANTS.items():
            res = run_job(a.dir / f"{name}-{r}", env, a.n, a.factorisations)
            rows[name].append(res)
            print(f"  {name} #{r}: factorise+solve {' '.join(f'{t:.2f}' for t in res['factor'])}"
                  f" CPU-s, assemble {statistics.median(res['assemble']):.2f}, system time "
                  f"{res['sys_s']:.2f} s", flush=True)
    print(f"{rows['project'][0]['ndof']} dofs, {a.repeats} processes x {a.factorisations} "
          "factorisations per variant (medians; factorisations after the first):")
    med = {}
    for name, rs in rows.items():
        fac = statistics.median(t for x in rs for t in x["factor"][1:])
        first = statistics.median(x["factor"][0] for x in rs)
        asm = statistics.median(t for x in rs for t in x["assemble"])
        sys_s = statistics.median(x["sys_s"] for x in rs)
        med[name] = fac
        print(f"  {name:>8s}: factorise+solve {fac:.2f} CPU-s (first {first:.2f}), assemble "
              f"{asm:.2f} CPU-s, process system time {sys_s:.2f} s")
    # the children's peak RSS is a running maximum over all of them: say it once
    print(f"  peak resident memory of the largest process: "
          f"{max(x['maxrss_mb'] for rs in rows.values() for x in rs):.0f} MB")
    u = np.array([x["umax"] for rs in rows.values() for x in rs])
    print(f"ratio system / project: {med['system'] / med['project']:.2f}; solutions differ by "
          f"{np.ptp(u) / np.abs(u).max():.1e} (relative)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
