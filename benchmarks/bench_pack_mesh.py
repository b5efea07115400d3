"""Benchmark: packing + both gmsh meshes at paper scale, and how they grow with
``packing.g_min`` and the mesh sizes.

Usage: ``.venv/bin/python benchmarks/bench_pack_mesh.py [--quick] [--threads N]``.
Prints medians of wall-clock times (s), element counts and qualities; not a test.
Target (issue 2): pack + both meshes ≤ 30 s for the ``paper`` preset on 2 cores.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from cemgran.config import preset, with_value
from cemgran.meshing import mesh_stage
from cemgran.packing import fabric_statistics, generate_packing, write_packing

# The mesh sizes proposed for the paper preset (see the meshing report).
RECOMMENDED = {"mesh__h_fine": 0.03, "mesh__h_coarse": 0.25, "mesh__grading_distance": 0.25,
               "mesh__h_wave": 0.12}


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
    rep = mesh_stage(cfg, work, threads=threads, figures=False)
    t_mesh = time.perf_counter() - t1
    st = fabric_statistics(pk)
    return {"pack_s": t_pack, "mesh_s": t_mesh, "total_s": time.perf_counter() - t0,
            "rep": rep, "stats": st}


def row(label: str, r: dict) -> str:
    lo, wv = r["rep"]["loading"], r["rep"]["wave"]
    return (f"{label:<28} {r['pack_s']:6.2f} {lo['mesh_time_s']:6.2f} {wv['mesh_time_s']:6.2f} "
            f"{r['total_s']:6.2f} {lo['triangles']:>8} {lo['min_sicn']:5.2f} "
            f"{100 * lo['bond_area_max_rel_error']:5.1f} {wv['triangles']:>8} "
            f"{2 * wv['p2_nodes']:>8} {wv['min_sicn']:5.2f} "
            f"{100 * wv['bond_area_max_rel_error']:5.1f}")


HEADER = (f"{'case':<28} {'pack':>6} {'load':>6} {'wave':>6} {'total':>6} {'load_tri':>8} "
          f"{'SICN':>5} {'dA%':>5} {'wave_tri':>8} {'P2dofs':>8} {'SICN':>5} {'dA%':>5}")
NOTE = ("times s (load/wave: gmsh 2D+write+check of each mesh; total includes geometry and "
        "report); P2dofs = 2 × P2 nodes of the wave mesh; dA% = worst relative bond-area "
        "error of the mesh vs the analytic area")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="only the paper preset, 3 runs")
    ap.add_argument("--threads", type=int, default=1, help="gmsh threads")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        print("== paper preset, config defaults (3 runs, medians)")
        runs = [pack_and_mesh(_cfg(), work, args.threads) for _ in range(3)]
        med = {k: statistics.median(r[k] for r in runs) for k in ("pack_s", "mesh_s",
                                                                   "total_s")}
        st = runs[0]["stats"]
        print(f"pack {med['pack_s']:.2f} s, meshes {med['mesh_s']:.2f} s, "
              f"total {med['total_s']:.2f} s (target ≤ 30 s)")
        w = st["beads_on_wall"]
        print(f"packing: fraction {st['packing_fraction']:.6f}, bonds {st['n_bonds']}, "
              f"bond/bead area {100 * st['bond_bead_area_ratio']:.3f} %, bond/total "
              f"{100 * st['bond_total_area_ratio']:.3f} %, λ {st['lambda']:.3f}, "
              f"bonds < 0.05 mm {st['bonds_length_below_0.05mm']}, median length "
              f"{1e3 * st['length_median_mm']:.1f} µm, max {1e3 * st['length_max_mm']:.0f} µm, "
              f"fabric anisotropy {st['fabric_anisotropy']:.3f}, wall beads bottom/right/"
              f"top/left {w['bottom']}/{w['right']}/{w['top']}/{w['left']}")
        print(HEADER)
        print(row("paper defaults", runs[1]))
        rec = [pack_and_mesh(_cfg(**RECOMMENDED), work, args.threads) for _ in range(3)]
        rec.sort(key=lambda r: r["total_s"])
        print(row("recommended sizes (median)", rec[1]))
        if args.quick:
            print(NOTE)
            return
        print("\n== seeds (config defaults)")
        print(HEADER)
        for seed in (2, 3):
            print(row(f"seed {seed}", pack_and_mesh(_cfg(packing__seed=seed), work,
                                                     args.threads)))
        print("\n== g_min (mm): gaps, bond lengths and mesh quality")
        print(HEADER)
        for g in (0.005, 0.01, 0.02, 0.03):
            r = pack_and_mesh(_cfg(packing__g_min=g), work, args.threads)
            print(row(f"g_min {g}", r) + f"   bonds<50µm {r['stats']['bonds_length_below_0.05mm']}")
        print("\n== loading mesh sizes (h_fine, h_coarse, grading) mm")
        print(HEADER)
        for hf, hc, gd in ((0.02, 0.15, 0.3), (0.02, 0.2, 0.25), (0.025, 0.2, 0.25),
                           (0.03, 0.25, 0.25), (0.04, 0.25, 0.25)):
            r = pack_and_mesh(_cfg(mesh__h_fine=hf, mesh__h_coarse=hc,
                                   mesh__grading_distance=gd), work, args.threads)
            print(row(f"h_f {hf} h_c {hc} d {gd}", r))
        print("\n== wave mesh size h_wave mm")
        print(HEADER)
        for hw in (0.06, 0.08, 0.1, 0.12, 0.15):
            r = pack_and_mesh(_cfg(mesh__h_wave=hw), work, args.threads)
            print(row(f"h_wave {hw}", r))
        print(NOTE)


if __name__ == "__main__":
    main()
