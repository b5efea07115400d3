"""Benchmark of the mesh writer and reader of ``edp/mesh_file.idp`` against savemesh / readmesh.

    python benchmarks/bench_mesh_file.py RUN_DIR [--state initial] [--repeat 3]

Reads ``RUN_DIR/loading/states/<state>/mesh.msh`` (a loading snapshot, any format), then
writes and reads it back ``--repeat`` times each way: ``WriteGmshMesh`` +
``ReadMeshAnyFormat`` (MSH 2.2, what every state, checkpoint and re-mesh round trip uses)
and ``savemesh`` + ``readmesh`` (bamg's, for comparison). Prints the median
CPU seconds of each write and read, the file sizes and the triangles each read gave back.
Where savemesh's file holds fewer triangles than the mesh (see mesh_file.idp), readmesh is
not tried. Not a pass/fail test.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
from pathlib import Path

from stored_state import state_mesh

from cemgran.freefem import EDP_DIR, run, write_pref

PROGRAM = """load "gmsh"
include "mesh_file.idp"
mesh Th;
ReadMeshAnyFormat(Th, "{mesh}")
for (int r = 0; r < {repeat}; ++r) {{
  real t0 = clock();
  WriteGmshMesh(Th, "own.msh")
  real tw = clock() - t0;
  mesh Ta;
  t0 = clock();
  ReadMeshAnyFormat(Ta, "own.msh")
  real tr = clock() - t0;
  cout << "BENCH way=msh22 write=" << tw << " read=" << tr << " nt=" << Th.nt
       << " nt_read=" << Ta.nt << endl;
  int saved = 1;
  t0 = clock();
  try {{
    savemesh(Th, "bamg.msh");
  }} catch (...) {{
    saved = 0;
  }}
  tw = clock() - t0;
  int ntFile = -1;
  if (saved) {{
    ifstream fh("bamg.msh");
    int nvFile;
    fh >> nvFile >> ntFile;
  }}
  if (saved && ntFile != Th.nt)
    cout << "BENCH way=savemesh lost write=" << tw << " nt=" << Th.nt << " nt_file=" << ntFile
         << endl;
  if (saved && ntFile == Th.nt) {{
    mesh Tb;
    t0 = clock();
    Tb = readmesh("bamg.msh");
    tr = clock() - t0;
    cout << "BENCH way=savemesh write=" << tw << " read=" << tr << " nt=" << Th.nt
         << " nt_read=" << Tb.nt << endl;
  }}
  if (!saved) cout << "BENCH way=savemesh refused" << endl;
}}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, nargs="?",
                    help="a paper-scale run directory (without one: nothing to do)")
    ap.add_argument("--state", default="initial")
    ap.add_argument("--repeat", type=int, default=3, help="write/read rounds (median)")
    a = ap.parse_args(argv)
    mesh = state_mesh(__file__, a.run_dir, a.state)
    if mesh is None:
        return 0 if a.run_dir is None else 2
    if a.repeat < 1:
        print(f"--repeat must be at least 1, got {a.repeat}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "mesh_file.idp").write_text((EDP_DIR / "mesh_file.idp").read_text())
        write_pref(work)
        prog = work / "bench_mesh_file.edp"
        prog.write_text(PROGRAM.format(mesh=mesh.resolve(), repeat=a.repeat))
        text = run(prog, timeout=1200)
        sizes = {way: (work / f).stat().st_size / 1e6 if (work / f).is_file() else float("nan")
                 for way, f in (("msh22", "own.msh"), ("savemesh", "bamg.msh"))}
    print(f"mesh file benchmark: {mesh}, {a.repeat} rounds (median CPU-s)")
    refused = text.count("BENCH way=savemesh refused")
    if refused:
        print(f" savemesh: refused by bamg in {refused} of {a.repeat} rounds")
    lost = re.findall(r"BENCH way=savemesh lost write=(\S+) nt=(\d+) nt_file=(\d+)", text)
    if lost:
        print(f" savemesh: in {len(lost)} of {a.repeat} rounds its file holds {lost[0][2]} of "
              f"{lost[0][1]} triangles (write {statistics.median(float(w) for w, _, _ in lost):.2f}"
              " CPU-s; readmesh of such a file crashed FreeFEM: not tried)")
    for way in ("msh22", "savemesh"):
        rows = [dict(kv.split("=") for kv in m.group(1).split())
                for m in re.finditer(rf"BENCH way={way} (write=.*)", text)]
        if not rows:
            continue
        w = statistics.median(float(r["write"]) for r in rows)
        r_ = statistics.median(float(r["read"]) for r in rows)
        print(f"{way:>9s}: write {w:.2f}, read {r_:.2f} CPU-s; {sizes[way]:.1f} MB; "
              f"{rows[0]['nt_read']} of {rows[0]['nt']} triangles read back")
    return 0


if __name__ == "__main__":
    sys.exit(main())
