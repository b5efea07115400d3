"""Quick start: run a preset, read what it made, measure a dv/v, draw two figures.

    python examples/quickstart.py [OUT_DIR] [PRESET]

``small`` (the default) takes about 2–3 minutes on 2 cores; ``block`` (a homogeneous
rectangle of cement) takes seconds.
"""

import sys
from pathlib import Path

import cemgran

out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/quickstart")
preset = sys.argv[2] if len(sys.argv) > 2 else "small"

cfg = cemgran.configure(preset, **{"probe.n_receivers": 50})
run = cemgran.run(cfg, out, jobs=2)

curve = run.curve
print(f"loading: {len(curve['strain'])} steps to {100 * curve['strain'][-1]:.2f} % strain, "
      f"peak stress {curve['stress'].max():.1f} MPa, final d_ave {100 * curve['d_ave'][-1]:.3f} %")
print("states:", ", ".join(run.states))
print(f"M0 = {run.summary['M0_GPa']:.2f} GPa")

# dv/v of the last state against the initial one, from the summed records
f = max(cfg.probe.frequencies_MHz)
d = cfg.probe.directions[0]
ref = run.stream("initial", f, d, summed=True)[0]
cur = run.stream(run.states[-1], f, d, summed=True)[0]
result = cemgran.measure_pair(ref, cur, method="stretching", allow_low_cc=True)
print(f"stretching dv/v ({run.states[-1]} against initial, {f:g} MHz): "
      f"{100 * result.dvv:+.3f} % ± {100 * result.error:.3f} %")

cemgran.plot_curve(run).savefig(out / "quickstart_curve.png", dpi=120)
cemgran.plot_velocity(run).savefig(out / "quickstart_velocity.png", dpi=120)
print(f"figures: {out / 'quickstart_curve.png'}, {out / 'quickstart_velocity.png'}")
