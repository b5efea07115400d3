"""Benchmark of the erosion of crushed cement (``edp/erosion.idp``) on a stored state.

    python benchmarks/bench_erosion.py RUN_DIR [--state initial] [--counts 1,10,100]

Loads ``RUN_DIR/loading/states/<state>/mesh.msh`` (a loading snapshot), and for each count
n marks the n smallest bond triangles as crushed (a zero motion and an area threshold just
above the n-th smallest bond area, so through MarkCrushed as the loading calls it), then
builds the eroded mesh (components, trunc, relabelling, the MSH 2.2 round trip). Prints the
CPU seconds of the marking and of the new mesh, the triangles marked and removed; not a
pass/fail test. Each count starts from the stored mesh.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from pathlib import Path

from stored_state import state_mesh

from cemgran.freefem import EDP_DIR, run, write_pref
from cemgran.loading import BOND_TAG0

PROGRAM = """load "gmsh"
string workDir = ".";
int bondTag0 = {bond_tag0};
include "mesh_file.idp"
mesh Th;
ReadMeshAnyFormat(Th, "{mesh}")
fespace P0h(Th, P0);
fespace V1h(Th, P1);
include "erosion.idp"
erodeMaxArea = 1e30;
real[int] bondAreas(Th.nt);
int nb = 0;
for (int k = 0; k < Th.nt; ++k) if (Th[k].label >= bondTag0) {{ bondAreas[nb] = Th[k].area; ++nb; }}
bondAreas.resize(nb);
bondAreas.sort;
int[int] counts = [{counts}];
V1h m1 = 0, m2 = 0;
for (int c = 0; c < counts.n; ++c) {{
  real aMin = 0.5 * (bondAreas[counts[c] - 1] + bondAreas[counts[c]]);
  real t0 = clock();
  MarkCrushed(m1, m2, aMin)
  real tMark = clock() - t0;
  mesh Tn = Th;
  int[int] n2o(1);
  t0 = clock();
  ErodedMesh(Tn, n2o)
  cout << "BENCH n=" << counts[c] << " nt=" << Th.nt << " mark=" << tMark << " mesh="
       << clock() - t0 << " marked=" << nCrushed << " removed=" << lastEroded << endl;
  nEroded = 0; erodedArea = 0.;
}}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, nargs="?",
                    help="a paper-scale run directory (without one: nothing to do)")
    ap.add_argument("--state", default="initial")
    ap.add_argument("--counts", default="1,10,100",
                    help="numbers of smallest bond triangles marked, comma-separated")
    a = ap.parse_args(argv)
    mesh = state_mesh(__file__, a.run_dir, a.state)
    if mesh is None:
        return 0 if a.run_dir is None else 2
    counts = [int(c) for c in a.counts.split(",")]
    if min(counts) < 1:
        print(f"--counts must be positive integers, got {a.counts!r}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for lib in ("erosion.idp", "mesh_file.idp"):
            shutil.copy(EDP_DIR / lib, work / lib)
        write_pref(work)
        prog = work / "bench_erosion.edp"
        prog.write_text(PROGRAM.format(mesh=mesh.resolve(), bond_tag0=BOND_TAG0,
                                       counts=", ".join(map(str, counts))))
        text = run(prog, timeout=1200)
    print(f"erosion benchmark: {mesh}")
    for m in re.finditer(r"BENCH (.*)", text):
        fields = dict(kv.split("=") for kv in m.group(1).split())
        print(f"n={fields['n']:>5s}  of {fields['nt']} triangles: marking "
              f"{float(fields['mark']):.2f} CPU-s, eroded mesh {float(fields['mesh']):.2f} "
              f"CPU-s; marked {fields['marked']}, removed {fields['removed']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
