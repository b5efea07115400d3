"""Benchmark of the contact on the load steps of a stored loading checkpoint: the force's
rounding (``contactBand``, ``edp/contact.idp``), and the run's own libraries against this
checkout's.

    python benchmarks/bench_contact_band.py RUN_DIR --step 70 [--steps 2] [--bands 0,2.5e-4]
        [--checkout-libraries contact.idp]

For each band (0 is the unrounded penalty k l max(c - g, 0)) it copies the run's loading
program and libraries into a scratch directory, sets the band, and continues the loading
from checkpoint ``--step`` for ``--steps`` steps with the Newton iterations printed. With
``--checkout-libraries``, each band runs twice: with the run's libraries, and with those
files taken from this checkout's ``edp/`` instead (``contact.idp``: the pairs' tangent of
the code at hand against the one the run was made with). It reports, per step, the Newton
iterations, the factorisations, how often the set of active pairs changed, the CPU
seconds and the stress, and how far the stress and d_ave of each variant differ from the
first. The runs are one after the other, each in a fresh FreeFEM process.
Not a pass/fail test.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from pathlib import Path

from cemgran.freefem import run

NEWTON = re.compile(r"newton (\d+) residual (\S+) mode (\d+) .* sig (\S+) factor (\d+) t (\S+)")
# The end of mechanics.idp's Newton trace line (-newton-trace 1), where the signature of
# the active pairs, the factorisations and the CPU clock are added.
TRACE_END = '" plastic_points " << plast[].sum << endl;'


def patched(text: str, pattern: str, repl: str, what: str) -> str:
    """``text`` with ``pattern`` (a regex, multi-line) replaced once; exits naming ``what``
    when the program has no such line (a program or library this script does not know)."""
    new, n = re.subn(pattern, repl, text, count=1, flags=re.M)
    if n == 0:
        sys.exit(f"cannot patch {what}: no match for {pattern!r}")
    return new


EDP_DIR = Path(__file__).resolve().parents[1] / "edp"


def prepare(run_dir: Path, work: Path, step: int, steps: int, band: float,
            libraries: tuple[str, ...] = ()) -> Path:
    """A copy of the run's loading program that restarts from ``step`` with ``band``, the
    library files named in ``libraries`` taken from this checkout's ``edp/``."""
    src = run_dir / "loading"
    ckpt = src / "ckpt" / f"step_{step}"
    if not (ckpt / "state.txt").is_file():
        sys.exit(f"no checkpoint {ckpt}: list {src / 'ckpt'}")
    work.mkdir(parents=True)
    for f in src.iterdir():     # the program, its libraries and the files it reads
        if f.is_file():
            shutil.copy(f, work / f.name)
    for name in libraries:
        if not (EDP_DIR / name).is_file():
            sys.exit(f"no library {name} in {EDP_DIR}")
        shutil.copy(EDP_DIR / name, work / name)
    (work / "ckpt").mkdir()
    shutil.copytree(ckpt, work / "ckpt" / ckpt.name)
    (work / "curve.txt").write_text("")
    prog = work / "quasistatic.edp"
    text = prog.read_text()
    text = patched(text, r"^string workDir = .*$", f'string workDir = "{work}";', "workDir")
    text = patched(text, r"^int checkpointEvery = .*$", "int checkpointEvery = 100000;",
                   "checkpointEvery")
    # stop after the steps asked for: no states, no checkpoints, the same dl per step
    text = patched(text, r"^(for \(int step = max\(restartStep, 0\) \+ 1; step <= )(\w+)(;)",
                   rf"\1min(\2, {step + steps})\3", "the load-step loop")
    if re.search(r"^contactBand = .*;", text, flags=re.M):
        text = patched(text, r"^contactBand = [^;]*;", f"contactBand = {band!r};", "contactBand")
    else:       # a program rendered before the band was an option
        text = patched(text, r'^include "contact\.idp"$',
                       f'include "contact.idp"\ncontactBand = {band!r};', "contact.idp")
    prog.write_text(text)
    mech = work / "mechanics.idp"
    m = mech.read_text()
    if TRACE_END not in m:
        sys.exit(f"cannot patch mechanics.idp's Newton trace: no {TRACE_END!r}")
    m = m.replace(TRACE_END, TRACE_END.replace(
        " << endl;", ' << " sig " << contactSig << " factor " << nFactor << " t " << clock()'
        " << endl;"))
    mech.write_text(m)
    return prog


def parse(out: str) -> list[dict]:
    """Per accepted step: iterations, factorisations, active-set changes, CPU, stress."""
    steps, sigs, last_t, start_t = [], [], None, None
    for line in out.splitlines():
        m = NEWTON.search(line)
        if m:
            sigs.append(float(m.group(4)))
            last_t = float(m.group(6))
            start_t = last_t if start_t is None else start_t
            continue
        if line.startswith("PROGRESS"):
            f = dict(kv.split("=", 1) for kv in line.split()[1:])
            changes = sum(a != b for a, b in zip(sigs, sigs[1:]))
            steps.append({"step": int(f["step"]), "iterations": int(f["iters"]),
                          "factor": int(f["factor"]), "set_changes": changes,
                          "cpu_s": (last_t or 0.0) - (start_t or 0.0),
                          "stress": float(f["stress"]), "d_ave": float(f["d_ave"])})
            sigs, start_t = [], last_t
    return steps


def relative(value: float, ref: float) -> str:
    """``value`` against ``ref``: their relative difference, or the difference itself
    (marked "abs") where ``ref`` is 0 (d_ave before any damage)."""
    return f"{value / ref - 1:+.2e}" if ref else f"{value - ref:+.2e} abs"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, nargs="?",
                    help="a paper-scale run directory (without one: nothing to do)")
    ap.add_argument("--step", type=int, default=70, help="the checkpoint to start from")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--bands", default="0,2.5e-4", help="mm, comma-separated")
    ap.add_argument("--checkout-libraries", default="",
                    help="comma-separated library files (e.g. contact.idp) to run again "
                         "from this checkout's edp/")
    a = ap.parse_args(argv)
    if a.run_dir is None:
        print(f"{Path(__file__).name}: needs a run directory with loading states; skipped")
        return 0
    checkout = tuple(n for n in a.checkout_libraries.split(",") if n)
    variants = [(float(b), libs) for b in a.bands.split(",")
                for libs in (((), checkout) if checkout else ((),))]
    results = {}
    with tempfile.TemporaryDirectory(prefix="cemgran-band-") as tmp:
        for i, (band, libs) in enumerate(variants):
            label = f"band {1e3 * band:5.2f} um, " + ("checkout " + ",".join(libs) if libs
                                                       else "the run's libraries")
            prog = prepare(a.run_dir.resolve(), Path(tmp) / f"variant-{i}", a.step, a.steps,
                           band, libs)
            results[label] = parse(run(prog, ["-restart", str(a.step), "-newton-trace", "1"]))
            for r in results[label]:
                print(f"{label}  step {r['step']}: {r['iterations']:3d} "
                      f"iterations, {r['set_changes']:3d} active-set changes, factorisations "
                      f"to {r['factor']}, {r['cpu_s']:6.1f} CPU-s, stress {r['stress']:.4f} "
                      f"MPa, d_ave {r['d_ave']:.6g}", flush=True)
    labels = list(results)
    for b in labels[1:]:
        for r0, r in zip(results[labels[0]], results[b]):
            print(f"step {r['step']}: {b} vs {labels[0]}: iterations "
                  f"{r['iterations']} / {r0['iterations']}, CPU {r['cpu_s']:.0f} / "
                  f"{r0['cpu_s']:.0f} s, stress {relative(r['stress'], r0['stress'])}, d_ave "
                  f"{relative(r['d_ave'], r0['d_ave'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
