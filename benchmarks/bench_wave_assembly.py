"""Benchmark of the wave system's assembly on a stored state's mesh: whole then halved,
against FreeFEM's half storage directly.

    python benchmarks/bench_wave_assembly.py RUN_DIR [--state e0.0084] [--timeout 3600]

The wave program (``templates/wave.edp.j2``) factorises its system A = M + β dt² K
symmetrically. It assembles A whole and halves it with ``set(A, solver = sparsesolver,
sym = 1)``; assembled into half storage directly (the varf option ``sym = 1``), FreeFEM's
hash table collides on some meshes (a `paper` state re-meshed at step 40: more than
12 min). This assembles the same form (the wave's mass and stiffness, glass constants, the
walls held) on ``RUN_DIR/loading/states/<state>/mesh.msh`` both ways, whole first, and
prints their CPU seconds, their entries and how far their products with one vector
differ. The half-storage assembly is stopped at ``--timeout`` and then reported as longer.
Not a pass/fail test.
"""

from __future__ import annotations

import re
import sys
import tempfile
from pathlib import Path

from stored_state import parsed_state, program_directory, state_parser

from cemgran.freefem import FreeFemError, run

PROGRAM = """load "gmsh"
include "mesh_file.idp"
include "newmark.idp"
mesh Th0;
ReadMeshAnyFormat(Th0, "{mesh}")
mesh Th = trunc(Th0, 1, label = 6);
fespace Vh(Th, [P2, P2]);
// glass (Table 1: 2600 kg/m3 = 2.6e-3 in mm/us/MPa units, E 60 GPa, nu 0.24), dt 1/6 us
real rho = 2.6e-3, lam = 60000. * 0.24 / (1.24 * 0.52), mu = 60000. / 2.48;
real c = 0.25 / 36.;
varf vSystem([u1, u2], [w1, w2]) = wnMassForm(Th, u1, u2, w1, w2, rho)
    + wnStiffForm(Th, u1, u2, w1, w2, (c * lam), (c * mu))
    + on(1, u2 = 0) + on(2, 4, u1 = 0);
// a smooth vector, zero where a wall holds a component (rows of the tgv 1e30)
varf vFixed([u1, u2], [w1, w2]) = on(1, u2 = 1) + on(2, 4, u1 = 1);
real[int] fixed = vFixed(0, Vh, tgv = 1);
Vh [p1, p2] = [sin(3. * x) * cos(2. * y), cos(x + y)];
fixed *= -1.;
fixed += 1.;
p1[] = p1[] .* fixed;
real t0 = clock();
matrix Aw = vSystem(Vh, Vh);
set(Aw, solver = sparsesolver, sym = 1);
real tw = clock() - t0;
real[int] yw = Aw * p1[];
cout << "BENCH way=whole cpu=" << tw << " nnz=" << Aw.nnz << " ndof=" << Vh.ndof
     << " nt=" << Th.nt << endl;
cout.flush;
t0 = clock();
matrix Ah = vSystem(Vh, Vh, solver = sparsesolver, sym = 1);
real th = clock() - t0;
real[int] yh = Ah * p1[];
yh -= yw;
cout << "BENCH way=half cpu=" << th << " nnz=" << Ah.nnz << " diff=" << yh.linfty / yw.linfty
     << endl;
"""


def main(argv=None) -> int:
    ap = state_parser(__doc__, "e0.0084")
    ap.add_argument("--timeout", type=float, default=3600.0,
                    help="seconds the half-storage assembly may take before it is stopped")
    a, mesh, missing = parsed_state(__file__, ap, argv)
    if mesh is None:
        return missing
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        program_directory(work, ("mesh_file.idp", "newmark.idp"))
        prog = work / "bench_wave_assembly.edp"
        prog.write_text(PROGRAM.format(mesh=mesh.resolve()))
        log = work / "freefem.log"
        try:
            text = run(prog, timeout=a.timeout, log=log)
        except FreeFemError:
            text = log.read_text() if log.is_file() else ""
    rows = {m.group(1): dict(kv.split("=") for kv in m.group(2).split())
            for m in re.finditer(r"BENCH way=(\w+) (.*)", text)}
    if "whole" not in rows:
        print(f"the whole assembly did not finish:\n{text[-2000:]}", file=sys.stderr)
        return 1
    w = rows["whole"]
    print(f"wave system assembly on {mesh}: {w['ndof']} P2 dofs, {w['nt']} triangles")
    print(f"  whole, then halved by set(sym = 1): {float(w['cpu']):.1f} CPU-s, "
          f"{w['nnz']} entries")
    if "half" in rows:
        h = rows["half"]
        print(f"  half storage directly (varf sym = 1): {float(h['cpu']):.1f} CPU-s, "
              f"{h['nnz']} entries; the two products A p differ by {float(h['diff']):.1e} "
              "of their largest value")
    else:
        print(f"  half storage directly (varf sym = 1): more than {a.timeout:.0f} s "
              "(stopped)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
