"""Benchmark: packing + both gmsh meshes at paper scale.

Usage: ``.venv/bin/python benchmarks/bench_pack_mesh.py [--runs N] [--threads N] [--sweep]``.
Prints the medians of wall-clock times (s) over ``--runs`` runs of the ``paper`` preset,
the element counts, the P2 dofs (2 × P2 nodes) and the minimum SICN of both meshes, and
the bond-length statistics of the packing (Fig. 2); ``--sweep`` adds the loading mesh for
other numbers of elements across a bond (``mesh.bond_elements_across``). Not a test.
Targets (issue 31): loading mesh near or below 1 M P2 dofs.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from cemgran.config import preset, with_value
from cemgran.meshing import mesh_stage
from cemgran.packing import fabric_statistics, generate_packing, summary_line, write_packing


def _cfg(**over):
    cfg = preset("paper")
    for k, v in over.items():
        cfg = with_value(cfg, k.replace("__", "."), v)
    return cfg


def pack_and_mesh(cfg, work: Path, threads: int = 1) -> dict:
    t0 = time.perf_counter()
    pk = generate_packing(cfg)
    t_pack = time.perf_counter() - t0
    write_packing(pk, work / "packing.h5", cfg)
    t1 = time.perf_counter()
    rep = mesh_stage(cfg, work, threads=threads)
    t_mesh = time.perf_counter() - t1
    return {"pack_s": t_pack, "mesh_s": t_mesh, "total_s": time.perf_counter() - t0,
            "rep": rep, "stats": fabric_statistics(pk)}


def row(label: str, r: dict) -> str:
    lo, wv = r["rep"]["loading"], r["rep"]["wave"]
    return (f"{label:<22} {r['pack_s']:6.1f} {lo['mesh_time_s']:6.1f} {wv['mesh_time_s']:6.1f} "
            f"{r['total_s']:6.1f} {lo['triangles']:>8} {2 * lo['p2_nodes']:>8} "
            f"{lo['min_sicn']:5.2f} {100 * lo['bond_area_max_rel_error']:5.1f} "
            f"{wv['triangles']:>8} {2 * wv['p2_nodes']:>8} {wv['min_sicn']:5.2f}")


HEADER = (f"{'case':<22} {'pack':>6} {'load':>6} {'wave':>6} {'total':>6} {'load_tri':>8} "
          f"{'P2dofs':>8} {'SICN':>5} {'dA%':>5} {'wave_tri':>8} {'P2dofs':>8} {'SICN':>5}")
NOTE = ("times s (load/wave: gmsh 1D+2D+write+check of each mesh; total includes the "
        "geometry and the report); P2dofs = 2 × P2 nodes; dA% = worst relative bond-area "
        "error of the loading mesh against the analytic area")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=3, help="runs of the paper preset")
    ap.add_argument("--threads", type=int, default=1, help="gmsh threads")
    ap.add_argument("--sweep", action="store_true", help="also vary bond_elements_across")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        print(f"== paper preset, config defaults ({args.runs} runs, medians)")
        runs = [pack_and_mesh(_cfg(), work, args.threads) for _ in range(args.runs)]
        med = {k: statistics.median(r[k] for r in runs)
               for k in ("pack_s", "mesh_s", "total_s")}
        print(f"pack {med['pack_s']:.1f} s, meshes {med['mesh_s']:.1f} s, "
              f"total {med['total_s']:.1f} s")
        print(summary_line(runs[0]["stats"]))
        print(HEADER)
        runs.sort(key=lambda r: r["total_s"])
        print(row("paper (median run)", runs[len(runs) // 2]))
        if args.sweep:
            for n in (2.0, 4.0):
                print(row(f"{n:g} elements across",
                          pack_and_mesh(_cfg(mesh__bond_elements_across=n), work,
                                        args.threads)))
        print(NOTE)


if __name__ == "__main__":
    main()
