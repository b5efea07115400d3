"""Benchmark of the body-to-body contact search (``edp/contact.idp``) on a stored state.

    python benchmarks/bench_contact.py RUN_DIR [--state e0.0120] [--repeat 3] [--displace MM]

Loads ``RUN_DIR/loading/states/<state>/mesh.msh`` (a loading snapshot), builds the contact
lists and times the search, the check every Newton iteration makes of how far the
contact nodes moved since (recheck; no node moved here, so no new search), and one
residual evaluation, the recheck included (by default a zero increment: the pairs are
those of the state as it is). With ``--displace A`` the increment is the field
A (sin 40x cos 30y, cos 35x sin 45y) mm, which brings many free surfaces within the search
distance (on the paper mesh, 332 / 1332 / 3393 pairs for A = 0.005 / 0.02 / 0.05).
Prints the CPU seconds of each (median of the repeats) and the number of pairs; not a
pass/fail test.
"""

from __future__ import annotations

import re
import statistics
import sys
import tempfile
from pathlib import Path

from stored_state import parsed_state, program_directory, state_parser

from cemgran.config import load_config
from cemgran.freefem import run

PROGRAM = """load "MUMPS_seq"
load "gmsh"
include "getARGV.idp"
include "mesh_file.idp"
mesh Th;
ReadMeshAnyFormat(Th, "{mesh}")
fespace Vh(Th, [P2, P2]);
Vh [du1, du2] = [{amp} * sin(40. * x) * cos(30. * y), {amp} * cos(35. * x) * sin(45. * y)];
real kPen = {kpen}, W0 = {width}, H0 = {height}, contactDelta = 0.01;
matrix KcV, KcH;
int nContact = 0, nContactSearch = 0, nKcPairs = 0;
real contactSig = 0.;
include "contact.idp"
real t0 = clock();
ContactTopology
cout << "BENCH topology " << clock() - t0 << " edges " << n6 << " nodes " << nCN << endl;
for (int k = 0; k < {repeat}; ++k) {{
  t0 = clock();
  ContactSearch
  cout << "BENCH search " << clock() - t0 << " pairs " << nPairs << endl;
  t0 = clock();
  ContactRecheck
  cout << "BENCH recheck " << clock() - t0 << " searches " << nContactSearch << endl;
  real[int] r(Vh.ndof); r = 0.;
  t0 = clock();
  ContactResidual(r)
  cout << "BENCH residual " << clock() - t0 << " active " << nContact << endl;
}}
"""


def main(argv=None) -> int:
    ap = state_parser(__doc__, "e0.0120")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--displace", type=float, default=0.0,
                    help="amplitude (mm) of a displacement applied to the state first")
    a, mesh, missing = parsed_state(__file__, ap, argv)
    if mesh is None:
        return missing
    cfg = load_config(None, path=a.run_dir / "config.toml")
    kpen = cfg.beads.E / cfg.mesh.h_fine        # the loading stage's default penalty
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        program_directory(work, ("contact.idp", "mesh_file.idp"))
        prog = work / "bench_contact.edp"
        prog.write_text(PROGRAM.format(mesh=mesh.resolve(), kpen=kpen, width=cfg.cell.width,
                                       height=cfg.cell.height, repeat=a.repeat,
                                       amp=a.displace))
        text = run(prog, timeout=600)
    times: dict[str, list[float]] = {}
    info: dict[str, str] = {}
    for m in re.finditer(r"BENCH (\w+) ([0-9.eE+-]+) (.*)", text):
        times.setdefault(m.group(1), []).append(float(m.group(2)))
        info[m.group(1)] = m.group(3)
    print(f"contact benchmark: {mesh}")
    for name, ts in times.items():
        print(f"{name:>10s}  median {statistics.median(ts):.4f} CPU-s over {len(ts)}  "
              f"({info[name]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
