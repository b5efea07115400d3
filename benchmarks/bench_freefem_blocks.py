"""Benchmark of what a braced block costs in a FreeFEM loop.

FreeFEM times every list of instructions in braces it executes (it reads the process's
CPU clock on entry and after each instruction, ``clock_gettime`` system calls), so a loop
whose body is ``{ ... }`` pays that per iteration, where a loop with one statement and no
braces does not. The edp/ macros run per Newton iteration or per load step are written
for it (contact.idp: sparse products; loading_io.idp, mechanics.idp: loops of one
statement). This times the same assignment over ``--n`` iterations written both ways,
and with two statements in the block, in one FreeFEM process, and prints the cost per
iteration (median of ``--repeats``).

    .venv/bin/python benchmarks/bench_freefem_blocks.py [--n 200000] [--repeats 5]

Prints a table; not a pass/fail test.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
from pathlib import Path

PROGRAM = """include "getARGV.idp"
int n = getARGV("-n", 200000), reps = getARGV("-reps", 5);
real[int] a(n);
real s = 0.;
for (int r = 0; r < reps; ++r) {
  real t = clock();
  for (int i = 0; i < n; ++i) a[i] = 1.;
  cout << "BENCH no_braces " << (clock() - t) / n << endl;
  t = clock();
  for (int i = 0; i < n; ++i) { a[i] = 1.; }
  cout << "BENCH braces " << (clock() - t) / n << endl;
  t = clock();
  for (int i = 0; i < n; ++i) { a[i] = 1.; s += 1.; }
  cout << "BENCH braces_two_statements " << (clock() - t) / n << endl;
}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200000, help="loop iterations")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    from cemgran.freefem import run

    with tempfile.TemporaryDirectory() as tmp:
        prog = Path(tmp) / "blocks.edp"
        prog.write_text(PROGRAM)
        out = run(prog, ["-n", str(a.n), "-reps", str(a.repeats)], timeout=600)
    times: dict[str, list[float]] = {}
    for m in re.finditer(r"BENCH (\w+) (\S+)", out):
        times.setdefault(m.group(1), []).append(float(m.group(2)))
    print(f"FreeFEM loop of {a.n} iterations, CPU time per iteration (median of {a.repeats}):")
    base = statistics.median(times["no_braces"])
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"  {name:>26s}: {med * 1e6:7.3f} us  ({med / base:5.1f} x no braces)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
