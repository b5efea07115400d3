"""Assemble px39r: px37's sample and states to 1.65 %, px39e's curve (px37 -> px37stag ->
px37s2 to step 95, then main's program with the crush retry, 96-109) and its 2.17 % state,
px37r's probes of the states they share. For the report only; not a run of the pipeline."""
import hashlib, shutil, sys
from pathlib import Path
from cemgran.config import load_config
from cemgran.loading import write_loading_h5, read_curve, program_counts

R = Path("/work/runs")
out = R / "px39r"
if out.exists():
    shutil.rmtree(out)
(out / "loading" / "states").mkdir(parents=True)
cfg = load_config("paper-x")
(out / "config.toml").write_text(cfg.to_toml())
shutil.copy(R / "px37" / "packing.h5", out / "packing.h5")
shutil.copytree(R / "px37" / "mesh", out / "mesh")
head, rows = None, {}
for src, keep in ((R / "px37", lambda k: k <= 90), (R / "px37stag", lambda k: 91 <= k <= 95),
                  (R / "px39e", lambda k: k >= 96)):
    for line in (src / "loading" / "curve.txt").read_text().splitlines():
        if line.startswith("#"):
            head = head or line
        elif line.strip() and keep(int(line.split()[0])):
            rows[int(line.split()[0])] = line      # a later row of a step replaces it
(out / "loading" / "curve.txt").write_text("\n".join([head] + [rows[k] for k in sorted(rows)]) + "\n")
for s in ("initial", "e0.0040", "e0.0080", "e0.0120", "e0.0165"):
    shutil.copytree(R / "px37" / "loading" / "states" / s, out / "loading" / "states" / s)
last = R / "px39e" / "loading" / "states" / "e0.0217"
if last.is_dir():
    shutil.copytree(last, out / "loading" / "states" / "e0.0217")
shutil.copytree(Path("/tmp/px39r_probes"), out / "probes")
curve = read_curve(out / "loading" / "curve.txt")
sha = hashlib.sha256((R / "px39e" / "loading" / "quasistatic.edp").read_bytes()).hexdigest()
done = int(curve["step"][-1]) == cfg.loading.n_steps
counts = program_counts((R / "px39e" / "loading" / "freefem.log").read_text(), "DONE")
write_loading_h5(cfg, out, sha, {**counts, "completed": int(done), "resumed_from_step": 95,
                                 "composite": "px37 steps 1-90, px37stag 91-95, px39e 96-109"})
print(out, "steps", int(curve["step"][-1]), "completed", done)
