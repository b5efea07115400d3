"""Benchmark of the re-mesh transfer (``edp/transfer.idp``): the damage and stress a
loading reaches when it is re-meshed every few steps, with the fields carried by local L2
projection or by pointwise interpolation, against the same loading never re-meshed.

    python benchmarks/bench_transfer.py [--preset small] [--adapt-every 10] [--dir DIR]

Each case is a full loading of the preset (pack and mesh once, then one FreeFEM run per
case, one after the other). Per case it prints d_ave and the stress at the final strain,
the triangles, the re-meshes, the damage integral's change in each re-mesh's balancing
solve (the program's ``remesh: balanced ... int d changed by`` lines) and the wall time.
A transfer that carried the state faithfully would give the no-re-mesh d_ave up to the
finer mesh's own effect. Not a pass/fail test.
"""

from __future__ import annotations

import argparse
import re
import statistics
import time
from pathlib import Path

from cemgran.config import preset, validate, with_value
from cemgran.loading import load_stage, read_curve

BALANCED = re.compile(r"remesh: balanced \(residual \S+\), int d changed by (\S+)")


def run_case(cfg, root: Path, name: str, adapt_every: int, transfer: str) -> dict:
    """One loading of the packed and meshed ``root/base`` copied to ``root/name``."""
    import shutil

    d = root / name
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    for f in ("packing.h5", "mesh"):
        src = root / "base" / f
        (shutil.copytree if src.is_dir() else shutil.copy)(src, d / f)
    cfg = validate(with_value(cfg, "loading.adapt_every", adapt_every))
    t0 = time.monotonic()
    load_stage(cfg, d, transfer=transfer)
    wall = time.monotonic() - t0
    c = read_curve(d / "loading" / "curve.txt")
    log = (d / "loading" / "freefem.log").read_text()
    changes = [float(m) for m in BALANCED.findall(log)]
    return {"case": name, "d_ave_pct": 100 * float(c["d_ave"][-1]),
            "stress_MPa": float(c["stress"][-1]), "nt": int(c["nt"][-1]),
            "remeshes": int(c["remeshed"].sum()), "balance_d_change_pct":
            [round(100 * x, 1) for x in changes], "wall_s": wall}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--adapt-every", type=int, default=10)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/bench_transfer"))
    args = ap.parse_args(argv)
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    cfg = validate(preset(args.preset))
    base = args.dir / "base"
    if not (base / "mesh" / "loading.msh").is_file():
        base.mkdir(parents=True, exist_ok=True)
        pack_stage(cfg, base)
        mesh_stage(cfg, base)
    rows = [run_case(cfg, args.dir, "no-remesh", 0, "l2"),
            run_case(cfg, args.dir, "l2", args.adapt_every, "l2"),
            run_case(cfg, args.dir, "interpolate", args.adapt_every, "interpolate")]
    ref = rows[0]["d_ave_pct"]
    print(f"{args.preset}, re-meshed every {args.adapt_every} steps, to "
          f"{100 * cfg.loading.final_strain:.2f} %")
    print(f"{'case':<12} {'d_ave %':>8} {'vs none':>8} {'stress':>8} {'nt':>7} {'remesh':>6} "
          f"{'wall s':>7}  int d change in each balance (%)")
    for r in rows:
        print(f"{r['case']:<12} {r['d_ave_pct']:8.4f} {r['d_ave_pct'] / ref - 1:+8.1%} "
              f"{r['stress_MPa']:8.2f} {r['nt']:7d} {r['remeshes']:6d} {r['wall_s']:7.1f}  "
              f"{r['balance_d_change_pct']}")
    later = [(r["case"], statistics.median(r["balance_d_change_pct"][1:]))
             for r in rows[1:] if len(r["balance_d_change_pct"]) > 1]
    for case, med in later:
        print(f"{case}: median int d change of the balances after the first: {med:+.1f} %")


if __name__ == "__main__":
    main()
