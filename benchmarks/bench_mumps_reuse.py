"""Benchmark of the project's MUMPS solver (MUMPSREUSE, ``edp/plugin/cemgran_mumps.cpp``)
against FreeFEM's MUMPS_seq, on the loading's own mesh.

The loading factorises a new tangent several times a load step: in the same FE space
between mesh changes (the matrix variable reassembled in place), and in a new one after
every ALE move (``movemesh``). For each solver this runs, in fresh FreeFEM processes
interleaved (MUMPS_seq, MUMPSREUSE, MUMPS_seq, ...), a P2 elasticity matrix with an
unsymmetric term on the mesh given, assembled into one matrix variable, factorised and
solved ``--factorisations`` times in the same FE space, then as many times after a
small mesh move each. It prints the median CPU seconds of an assembly and of the first
solve after it (where the factorisation happens) in both cases, the first factorisation
of a process apart, MUMPSREUSE's count of analyses, and how far the solutions of the two
solvers differ.

Usage::

    .venv/bin/python benchmarks/bench_mumps_reuse.py RUN_DIR [--repeats 2] [--factorisations 4]

RUN_DIR is a run directory with ``mesh/loading.msh`` (``cemgran mesh --preset paper``).
Prints a table; not a pass/fail test.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
from pathlib import Path

FACTORISE_EDP = """\
load "gmsh"
load "MUMPS_seq"
load "cemgran_mumps"
include "getARGV.idp"
include "mesh_file.idp"
string meshFile = getARGV("-mesh", "loading.msh");
int nf = getARGV("-nf", 4), reuse = getARGV("-reuse", 1);
mesh Th = square(1, 1);
ReadMeshAnyFormat(Th, meshFile)
fespace Vh(Th, [P2, P2]);
Vh [u, v], [f1, f2] = [0., -1.];
real lambda = 30e3, mu = 25e3, skew = 1e3;    // MPa
varf vK([a1, a2], [w1, w2]) = int2d(Th, qft = qf2pT)(lambda * (dx(a1) + dy(a2)) * (dx(w1) + dy(w2))
    + 2. * mu * (dx(a1) * dx(w1) + dy(a2) * dy(w2) + 0.5 * (dy(a1) + dx(a2)) * (dy(w1) + dx(w2)))
    + skew * (dy(a1) * dx(w2) - dx(a2) * dy(w1))) + on(1, 3, a1 = 0., a2 = 0.);
matrix K;
cout.precision(16);
for (int k = 0; k < 2 * nf; ++k) {
  int moved = k >= nf;
  if (moved) Th = movemesh(Th, [x + 1e-5 * y, y]);
  lambda *= 1.01;
  real t0 = clock();
  if (reuse) K = vK(Vh, Vh, solver = "MUMPSREUSE");
  else K = vK(Vh, Vh, solver = sparsesolver);
  real t1 = clock();
  u[] = K^-1 * f1[];
  real t2 = clock();
  cout << "RESULT ndof=" << Vh.ndof << " moved=" << moved << " assemble=" << t1 - t0
       << " factor_solve=" << t2 - t1 << " umax=" << u[].linfty
       << " analyses=" << (reuse ? mumpsReuseAnalyses() : -1) << endl;
}
"""

RESULT_RE = re.compile(r"RESULT ndof=(\d+) moved=(\d) assemble=(\S+) factor_solve=(\S+) "
                       r"umax=(\S+) analyses=(-?\d+)")
VARIANTS = {"MUMPS_seq": 0, "MUMPSREUSE": 1}


def run_job(work: Path, mesh: Path, reuse: int, nf: int) -> list[tuple]:
    """One process: ``nf`` factorisations in the same FE space, ``nf`` after mesh moves."""
    import shutil

    from cemgran.freefem import EDP_DIR, run

    work.mkdir(parents=True, exist_ok=True)
    shutil.copy(EDP_DIR / "mesh_file.idp", work)       # the reader of cemgran's meshes
    prog = work / "factorise.edp"
    prog.write_text(FACTORISE_EDP)
    out = run(prog, ["-mesh", str(mesh), "-nf", str(nf), "-reuse", str(reuse)])
    rows = [(int(m[0]), int(m[1]), float(m[2]), float(m[3]), float(m[4]), int(m[5]))
            for m in RESULT_RE.findall(out)]
    if len(rows) != 2 * nf:
        sys.exit(f"the job printed {len(rows)} results of {2 * nf}:\n{out[-2000:]}")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="a run directory with mesh/loading.msh")
    ap.add_argument("--repeats", type=int, default=2, help="processes per solver")
    ap.add_argument("--factorisations", type=int, default=4,
                    help="per process and case (>= 2)")
    ap.add_argument("--dir", type=Path, default=Path("/tmp/cemgran-bench-mumps-reuse"))
    a = ap.parse_args(argv)
    mesh = (a.run_dir / "mesh" / "loading.msh").resolve()
    if not mesh.is_file():
        ap.error(f"{mesh} does not exist (run `cemgran mesh` first)")
    if a.factorisations < 2:
        ap.error("--factorisations must be at least 2 (the first is left out)")
    rows: dict[str, list[list[tuple]]] = {name: [] for name in VARIANTS}
    for r in range(a.repeats):
        for name, reuse in VARIANTS.items():
            res = run_job(a.dir / f"{name}-{r}", mesh, reuse, a.factorisations)
            rows[name].append(res)
            print(f"  {name} #{r}: factorise+solve "
                  f"{' '.join(f'{x[3]:.2f}' for x in res)} CPU-s", flush=True)
    print(f"{rows['MUMPSREUSE'][0][0][0]} dofs, {a.repeats} processes x "
          f"{a.factorisations} + {a.factorisations} factorisations per solver (medians, the "
          "first of a process apart):")
    med = {}
    for name, procs in rows.items():
        first = statistics.median(p[0][3] for p in procs)
        same = [x for p in procs for x in p[1:] if x[1] == 0]
        moved = [x for p in procs for x in p if x[1] == 1]
        med[name] = {case: (statistics.median(x[2] for x in xs),
                            statistics.median(x[3] for x in xs))
                     for case, xs in (("same", same), ("moved", moved))}
        analyses = max(x[5] for p in procs for x in p)
        print(f"  {name:>10s}: first factorise+solve {first:.2f} CPU-s; same FE space: assemble "
              f"{med[name]['same'][0]:.2f}, factorise+solve {med[name]['same'][1]:.2f}; after a "
              f"mesh move: assemble {med[name]['moved'][0]:.2f}, factorise+solve "
              f"{med[name]['moved'][1]:.2f}"
              + (f"; analyses per process {analyses}" if analyses >= 0 else ""))
    for case in ("same", "moved"):
        print(f"  ratio MUMPS_seq / MUMPSREUSE, factorise+solve, {case}: "
              f"{med['MUMPS_seq'][case][1] / med['MUMPSREUSE'][case][1]:.2f}")
    u = [x[4] for procs in rows.values() for p in procs for x in p]
    seq = [x[4] for p in rows["MUMPS_seq"] for x in p]
    reuse = [x[4] for p in rows["MUMPSREUSE"] for x in p]
    spread = max(abs(a_ - b_) for a_, b_ in zip(seq, reuse))
    print(f"  largest difference of max|u| between the solvers, step by step: "
          f"{spread / max(abs(t) for t in u):.1e} (relative)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
