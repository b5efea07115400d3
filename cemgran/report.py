"""The report of a run: the paper's figures again, ``summary.json`` and a table against the paper.

``report_stage`` reads the run directory (``analysis.json`` from :mod:`cemgran.measure`,
``loading.h5``, ``packing.h5``, the probes) and writes ``DIR/report/``: the figures
(PNG and PDF), ``summary.json`` and ``summary.md``. A figure whose inputs the run does
not have (no loading, one direction only, ...) is listed in ``summary.md`` with the reason.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from .config import RunConfig
from .cycles import cycles_markdown, loading_cycle_table, loading_rows
from .measure import reference_velocities, shear_markdown, shear_summary
from .probing import WAVE_MESH_PHRASES
from .store import atomic_write_text


@dataclass(frozen=True)
class PaperValue:
    """One quantity the paper reports.

    Attributes
    ----------
    key : str
        Name in ``summary.json``'s ``comparison``.
    label : str
        What it is, with its unit.
    value : float
        The paper's value.
    where : str
        Section or figure of the paper.
    scale : float
        Display factor (100 for percentages).
    """

    key: str
    label: str
    value: float
    where: str
    scale: float = 1.0


PAPER = (
    PaperValue("n_beads", "beads", 382, "§2.2"),
    PaperValue("n_bonds", "bonds", 956, "§2.2"),
    PaperValue("packing_fraction_initial", "packing fraction, initial (%)", 0.772, "§2.2", 100),
    PaperValue("packing_fraction_final", "packing fraction, final (%)", 0.784, "§2.2", 100),
    PaperValue("bond_bead_area_ratio", "bond / bead area (%)", 0.0632, "§2.2", 100),
    PaperValue("bond_total_area_ratio", "bond / total area (%)", 0.0488, "§2.2", 100),
    PaperValue("M0_GPa", "M0, initial P-wave modulus (GPa)", 12.6, "§2.5.1, Fig. 4"),
    PaperValue("strain_first_plastic", "first plastic strain (%)", 0.00096, "§2.5.2", 100),
    PaperValue("strain_first_damage", "first damage strain (%)", 0.00132, "§2.5.2", 100),
    PaperValue("d_ave_at_1.2%", "d_ave at 1.2 % strain (%)", 0.0054, "§3.3, Fig. 9", 100),
    PaperValue("dV_over_V_max", "largest dV/V in the elastic part, before the first damage (%)",
               0.01, "Fig. 12", 100),
    PaperValue("dV_over_V_final", "dV/V at the last state (%)", -0.10, "Fig. 12", 100),
    PaperValue("d_macro_over_d_ave_at_1%", "d_macro / d_ave at 1 % strain", 40.0, "§3.3, Fig. 13"),
    PaperValue("doublet_error_final", "doublet cumulative error, last state (%)", 0.005,
               "Fig. 14a", 100),
    PaperValue("doublet_over_tof_final", "doublet δv / time-of-flight dV/V of the same pulses,"
               " last state", 1.0, "Fig. 14b (\"very close\")"),
    PaperValue("Vx0_mps", "Vx before loading (m/s)", 2740.0, "§4"),
    PaperValue("Vy0_mps", "Vy before loading (m/s)", 2690.0, "§4"),
    # §4 compresses along x: "along" is the loading axis, x there, whichever axis a run
    # compresses along (a run along y gives the same ratios with x and y swapped)
    PaperValue("dV_along_final", "dV/V along the compression at the last step (%)", -0.07,
               "§4, Fig. 16", 100),
    PaperValue("dV_along_over_across_final",
               "dV/V along over across the compression, last step", 2.0, "§4, Fig. 16"),
    PaperValue("bond_damage_along_over_across_final",
               "damage of the bonds along / across the compression, last step", 3.0,
               "§4, Fig. 15d"),
)


def _interp_at(rows: list[dict], key: str, strain: float) -> float | None:
    pts = [(r["strain"], r[key]) for r in rows if r.get(key) is not None]
    if len(pts) < 2 or not pts[0][0] <= strain <= pts[-1][0]:
        return None
    s, v = zip(*pts)
    return float(np.interp(strain, s, v))


def run_values(cfg: RunConfig, out: Path, analysis: dict) -> dict[str, float | None]:
    """This run's value of every quantity of :data:`PAPER` (None where the run has none)."""
    vals: dict[str, float | None] = {p.key: None for p in PAPER}
    pk = out / "packing.h5"
    if pk.is_file():
        with h5py.File(pk, "r") as f:
            radius = f["beads/radius"][()]
            vals["n_beads"] = float(len(radius))
            vals["n_bonds"] = float(len(f["bonds/area"]))
            bead_area = float(f.attrs.get("bead_area", math.pi * np.sum(radius**2)))
            bond_area = float(np.sum(f["bonds/area"][()]))
            vals["packing_fraction_initial"] = float(f.attrs["packing_fraction"])
            vals["bond_bead_area_ratio"] = bond_area / bead_area
            vals["bond_total_area_ratio"] = bond_area / (cfg.cell.width * cfg.cell.height)
    ld = out / "loading.h5"
    if ld.is_file():
        with h5py.File(ld, "r") as f:
            for key in ("M0_GPa", "strain_first_plastic", "strain_first_damage"):
                v = f.attrs.get(key)
                vals[key] = float(v) if v is not None and np.isfinite(v) else None
            on = loading_rows(f["curve"])     # the monotonic loading, not the cycles
            c = {k: f["curve"][k][()][on] for k in ("strain", "d_ave", "packing_fraction")}
        vals["packing_fraction_final"] = float(c["packing_fraction"][-1])
        if c["strain"][-1] >= 0.012:
            vals["d_ave_at_1.2%"] = float(np.interp(0.012, c["strain"], c["d_ave"]))
    states = analysis.get("states", [])
    dv = [r["dV_over_V"] for r in states if r.get("dV_over_V") is not None]
    if dv:
        vals["dV_over_V_final"] = float(dv[-1])
    # The elastic part: the loaded states before the first damage (the initial state's 0
    # is no measurement of it; paper-x probes none there).
    first_damage = vals.get("strain_first_damage")
    elastic = [r["dV_over_V"] for r in states if r.get("dV_over_V") is not None
               and 0 < r["strain"] and first_damage is not None and r["strain"] <= first_damage]
    if elastic:
        vals["dV_over_V_max"] = float(max(elastic))
    vals["d_macro_over_d_ave_at_1%"] = _ratio_at(states, 0.01)
    dbl = analysis.get("doublet", [])
    if dbl:
        vals["doublet_error_final"] = float(dbl[-1]["error"])
        same = {r["name"]: r for r in analysis.get("states_doublet_frequency", [])}
        tof = same.get(dbl[-1]["name"], {}).get("dV_over_V")
        if tof:
            vals["doublet_over_tof_final"] = float(dbl[-1]["dv"]) / tof
    an = analysis.get("anisotropy", [])
    if an:
        vals["Vx0_mps"], vals["Vy0_mps"] = an[0]["Vx_mps"], an[0]["Vy_mps"]
        last = an[-1]
        along, across = ("x", "y") if cfg.loading.axis == "x" else ("y", "x")
        dv_along = last.get(f"dV{along}_over_V{along}")
        dv_across = last.get(f"dV{across}_over_V{across}")
        vals["dV_along_final"] = dv_along
        if dv_along is not None and dv_across:
            vals["dV_along_over_across_final"] = dv_along / dv_across
        if last.get(f"d_ave_{across}"):
            vals["bond_damage_along_over_across_final"] = (last[f"d_ave_{along}"]
                                                           / last[f"d_ave_{across}"])
    return vals


def _ratio_at(states: list[dict], strain: float) -> float | None:
    """d_macro / d_ave at ``strain``, both interpolated along the states."""
    dm = _interp_at(states, "d_macro", strain)
    da = _interp_at(states, "d_ave", strain)
    if dm is None or not da:
        return None
    return dm / da


def comparison_rows(values: dict[str, float | None]) -> list[dict]:
    """Rows of ``{key, label, paper, run, rel_diff, where}`` (values in display units)."""
    rows = []
    for p in PAPER:
        v = values.get(p.key)
        rel = None if v is None or p.value == 0 else (v - p.value) / abs(p.value)
        rows.append({"key": p.key, "label": p.label, "where": p.where,
                     "paper": p.value * p.scale,
                     "run": None if v is None else v * p.scale, "rel_diff": rel})
    return rows


def comparison_markdown(rows: list[dict], title: str) -> str:
    """The table against the paper as Markdown."""
    lines = [f"# {title}", "", "| quantity | where | paper | this run | relative difference |",
             "|---|---|---:|---:|---:|"]
    for r in rows:
        run = "—" if r["run"] is None else f"{r['run']:.4g}"
        rel = "—" if r["rel_diff"] is None else f"{100 * r['rel_diff']:+.1f} %"
        lines.append(f"| {r['label']} | {r['where']} | {r['paper']:.4g} | {run} | {rel} |")
    lines.append("")
    lines.append("— : not measured by this run (a preset without that experiment, or the "
                 "stage did not reach that strain).")
    return "\n".join(lines) + "\n"


def states_markdown(analysis: dict) -> str:
    """The per-state table (velocity, damage) as Markdown."""
    rows = analysis.get("states", [])
    if not rows:
        return ""
    out = [f"## States ({analysis.get('tof_frequency_MHz')} MHz time of flight, along "
           f"{analysis.get('direction')})", "",
           "| state | strain (%) | d_ave (%) | thickness (mm) | V (m/s) | V stats (m/s) | "
           "dV/V (%) | d_macro (%) | wave mesh |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    def pct(r, k):
        return "—" if r.get(k) is None else f"{100 * r[k]:.3f}"

    for r in rows:
        out.append(f"| {r['name']} | {100 * r['strain']:.3f} | {pct(r, 'd_ave')} | "
                   f"{r['thickness_mm']:.4f} | {r['V_mps']:.1f} | {r['V_stats_mps']:.1f} | "
                   f"{pct(r, 'dV_over_V')} | {pct(r, 'd_macro')} | "
                   f"{r.get('wave_mesh') or '—'} |")
    others = sorted({r["name"] for r in rows
                     if r.get("wave_mesh") and rows[0].get("wave_mesh")
                     and r["wave_mesh"] != rows[0]["wave_mesh"]})
    if others:
        out += ["", f"bamg refused the {rows[0]['wave_mesh']} wave mesh of "
                    f"{', '.join(others)}: probed on the mesh named in the last column "
                    "(ringed in Figures 12 and 13)."]
        refs = reference_velocities(rows)
        if refs:
            first = rows[0]["wave_mesh"]
            out.append("Their dV/V and d_macro are against the initial state probed on the "
                       "same kind of mesh: V0 = " + ", ".join(
                           f"{v:.1f} m/s on {WAVE_MESH_PHRASES.get(k, k)}"
                           for k, v in sorted(refs.items()))
                       + f" (on {WAVE_MESH_PHRASES.get(first, first)}: "
                       f"{rows[0]['V_mps']:.1f} m/s).")
        if any(r.get("reference_wave_mesh") == rows[0].get("wave_mesh")
               and r.get("wave_mesh") != rows[0].get("wave_mesh") for r in rows):
            out.append("The initial state was not probed on every state's kind of mesh: "
                       "those states' dV/V are against it on the first kind, not like for "
                       "like.")
    return "\n".join(out) + "\n"


def doublet_mesh_markdown(analysis: dict) -> str:
    """A word on the doublet's pairs of consecutive states probed on different kinds of
    wave mesh: their δv carries the change of mesh, which the time of flight's references
    measure on the initial state (``V0_mps`` of each kind)."""
    if not analysis.get("doublet"):
        return ""
    rows = analysis.get("states_doublet_frequency") or analysis.get("states", [])
    pairs = []
    for a, b in zip(rows, rows[1:]):
        if a.get("wave_mesh") and b.get("wave_mesh") and a["wave_mesh"] != b["wave_mesh"]:
            bias = (f"{100 * (b['V0_mps'] / a['V0_mps'] - 1):+.2f} % in V on the initial state"
                    if b.get("reference_wave_mesh") == b["wave_mesh"]
                    and a.get("reference_wave_mesh") == a["wave_mesh"] else "not measured")
            pairs.append(f"{a['name']} → {b['name']} ({a['wave_mesh']} → {b['wave_mesh']}: "
                         f"{bias})")
    if not pairs:
        return ""
    return ("The doublet compares consecutive states; these pairs change the kind of wave "
            "mesh, and their δv and the cumulative δv after them carry that change: "
            + "; ".join(pairs) + ".\n")


def loading_status(cfg: RunConfig, out: Path) -> dict:
    """Whether the loading reached its final strain: ``{completed, strain_reached, reason}``."""
    path = out / "loading.h5"
    if not path.is_file():
        return {"completed": False, "strain_reached": 0.0, "reason": "the loading did not run"}
    with h5py.File(path, "r") as f:
        done = bool(int(f.attrs.get("completed", 1)))
        reached = float(f["curve/strain"][()][loading_rows(f["curve"])].max())
        reason = str(f.attrs.get("stop_reason", ""))
        eroded = erosion_record(f)
        contacts = contact_record(f)
        crushed = crush_record(f)
        crossed = crossing_record(f)
        folded = fold_record(f)
    return {"completed": done, "strain_reached": reached,
            "final_strain": cfg.loading.final_strain, "reason": reason, **eroded, **contacts,
            **crushed, **crossed, **folded}


def _states_by_step(f: h5py.File, has) -> list[tuple[int, float, str, h5py.Group]]:
    """The stored states of ``loading.h5`` for which ``has(group)`` holds, as
    ``(step, strain, name, group)`` in load-step order (then strain, then name)."""
    if "states" not in f:
        return []
    states = [(int(g.attrs.get("step", 0)), float(g.attrs["strain"]), name, g)
              for name, g in f["states"].items() if has(g)]
    return sorted(states, key=lambda t: t[:3])


def crush_record(f: h5py.File) -> dict:
    """The crushed bonds of the stored states (meshed area below
    :data:`cemgran.loading.CRUSHED_BOND_AREA` of the packed one), from ``loading.h5``:
    ``{crushed_bonds_last, crushed_state_last, strain_first_crushed, most_crushed_bond,
    most_crushed_ratio}``, of the last state (by load step) and the first that had one;
    every value None in a file whose states carry no ``bond_area_ratio``."""
    out = dict.fromkeys(("crushed_bonds_last", "crushed_state_last", "strain_first_crushed",
                         "most_crushed_bond", "most_crushed_ratio"))
    states = _states_by_step(f, lambda g: "bond_area_ratio" in g)
    if not states:
        return out
    _, _, name, g = states[-1]
    ratio = g["bond_area_ratio"][...]
    j = int(np.nanargmin(ratio))
    out.update(crushed_bonds_last=int(g.attrs["crushed_bonds"]), crushed_state_last=name,
               most_crushed_bond=j, most_crushed_ratio=float(ratio[j]))
    first = [e for _, e, _, h in states if int(h.attrs["crushed_bonds"]) > 0]
    out["strain_first_crushed"] = first[0] if first else None
    return out


def crush_markdown(status: dict) -> str:
    """One paragraph on the crushed bonds (:func:`crush_record`) for ``summary.md``; ""
    where the states do not say."""
    n = status.get("crushed_bonds_last")
    if n is None:
        return ""
    from .loading import CRUSHED_BOND_AREA

    text = (f"Crushed bonds (meshed area below {100 * CRUSHED_BOND_AREA:.0f} % of the "
            f"packed one): {n} at the last stored state ({status['crushed_state_last']})")
    if status.get("strain_first_crushed") is not None:
        text += f", the first from ε = {100 * status['strain_first_crushed']:.2f} %"
    text += (f"; the most crushed, bond {status['most_crushed_bond']}, covers "
             f"{100 * status['most_crushed_ratio']:.0f} % of its packed area")
    return text + ".\n\n"


def crossing_record(f: h5py.File) -> dict:
    """Bodies crossing at the stored states (:func:`cemgran.loading.body_crossings`), from
    ``loading.h5``: ``{strain_first_crossing, crossing_state, crossing_vertices,
    crossing_regions, crossing_at_mm, crossing_depth_mm}``, of the first state (by load
    step) with a free-surface vertex inside another body and its deepest one; every
    value None where no state has one, or the states do not say."""
    out = dict.fromkeys(("strain_first_crossing", "crossing_state", "crossing_vertices",
                         "crossing_regions", "crossing_at_mm", "crossing_depth_mm"))
    states = _states_by_step(f, lambda g: int(g.attrs.get("crossing_vertices", 0)) > 0)
    if states:
        _, strain, name, g = states[0]
        out.update(strain_first_crossing=strain, crossing_state=name,
                   crossing_vertices=int(g.attrs["crossing_vertices"]),
                   crossing_regions=[int(r) for r in g.attrs["crossing_regions"]],
                   crossing_at_mm=[float(c) for c in g.attrs["crossing_at_mm"]],
                   crossing_depth_mm=float(g.attrs["crossing_depth_mm"]))
    return out


def crossing_markdown(status: dict) -> str:
    """One paragraph on bodies crossing (:func:`crossing_record`) for ``summary.md``; ""
    where none do."""
    from .meshing import region_name

    if status.get("crossing_state") is None:
        return ""
    a, b = status["crossing_regions"]
    x, y = status["crossing_at_mm"]
    return (f"**Bodies cross** from the state {status['crossing_state']} on (ε = "
            f"{100 * status['strain_first_crossing']:.2f} %): {status['crossing_vertices']} "
            f"free-surface vertices lie inside another body, which the body contact should "
            f"prevent; the deepest, of {region_name(a)}, lies "
            f"{1e3 * status['crossing_depth_mm']:.2f} µm inside {region_name(b)} at "
            f"({x:.3f}, {y:.3f}) mm; bamg refuses to re-mesh such a state (error 1100).\n\n")


def fold_record(f: h5py.File) -> dict:
    """Bonds folded onto their beads at the stored states
    (:func:`cemgran.loading.junction_void_angles`), from ``loading.h5``:
    ``{strain_first_fold, fold_state, junctions_folded_last, junction_void_min_deg}``: the
    first state (by load step) with a junction under
    :data:`cemgran.loading.FOLDED_JUNCTION_DEG`, and the last state's count and least
    angle; every value None where the states do not say."""
    out = dict.fromkeys(("strain_first_fold", "fold_state", "junctions_folded_last",
                         "junction_void_min_deg"))
    states = _states_by_step(f, lambda g: "junctions_folded" in g.attrs)
    if not states:
        return out
    g = states[-1][3]
    out.update(junctions_folded_last=int(g.attrs["junctions_folded"]),
               junction_void_min_deg=float(g.attrs["junction_void_min_deg"]))
    folded = [st for st in states if int(st[3].attrs["junctions_folded"]) > 0]
    if folded:
        out.update(strain_first_fold=folded[0][1], fold_state=folded[0][2])
    return out


def fold_markdown(status: dict) -> str:
    """One paragraph on bonds folded onto their beads (:func:`fold_record`) for
    ``summary.md``; "" where none is."""
    from .loading import FOLDED_JUNCTION_DEG

    if status.get("fold_state") is None:
        return ""
    return (f"**Bonds fold onto their beads** from the state {status['fold_state']} on (ε = "
            f"{100 * status['strain_first_fold']:.2f} %): at the last stored state "
            f"{status['junctions_folded_last']} junctions of a bond's free surface with its "
            f"bead enclose less than {FOLDED_JUNCTION_DEG:.0f}° of void (the least "
            f"{status['junction_void_min_deg']:.1f}°, against 144–147° as packed): cement "
            f"squeezed out of the neck lies along the bead.\n\n")


def erosion_record(f: h5py.File) -> dict:
    """What the loading eroded of crushed cement (``edp/erosion.idp``), from ``loading.h5``.

    ``{eroded_area_mm2, eroded_triangles, strain_first_erosion}``; the area is 0 and the
    strain None where nothing was eroded (or the program predates the erosion).
    """
    area = f["curve/eroded_area"][:] if "eroded_area" in f["curve"] else np.zeros(0)
    strain = f["curve/strain"][-len(area):] if len(area) else np.zeros(0)
    area = np.nan_to_num(area)
    hit = np.flatnonzero(area > 0)
    return {"eroded_area_mm2": float(area[-1]) if len(area) else 0.0,
            "eroded_triangles": int(f.attrs.get("program_eroded", 0)),
            "strain_first_erosion": float(strain[hit[0]]) if len(hit) else None}


def contact_record(f: h5py.File) -> dict:
    """The body-to-body contacts of the loading, from ``loading.h5``:
    ``{body_contacts_max, steps_with_body_contacts, strain_first_body_contact,
    contact_body_pairs, contact_bead_pairs, contact_own_bead_pairs}``: the most pairs of
    contact points active at once, in how many steps any was, from which strain (the
    curve), and how many pairs of bodies ever touched, of them how many bead against bead
    and how many a bond against one of its own beads (the ``contact/`` group; None in a
    file written before it existed, or without the packing). The sample is meant to need
    none: the paper reports no new contact between grains."""
    n = np.nan_to_num(f["curve/body_contacts"][:]) if "body_contacts" in f["curve"] \
        else np.zeros(0)
    strain = f["curve/strain"][-len(n):] if len(n) else np.zeros(0)
    hit = np.flatnonzero(n > 0)
    return {"body_contacts_max": int(n.max()) if len(n) else 0,
            "steps_with_body_contacts": int(len(hit)),
            "strain_first_body_contact": float(strain[hit[0]]) if len(hit) else None,
            **{k: int(f.attrs[k]) if k in f.attrs else None
               for k in ("contact_body_pairs", "contact_bead_pairs", "contact_own_bead_pairs")}}


def contacts_markdown(status: dict) -> str:
    """One paragraph of what touched during the loading (:func:`contact_record`'s counts),
    for ``summary.md``: the paper's sample needs none."""
    pairs, beads = status.get("contact_body_pairs"), status.get("contact_bead_pairs")
    first = status.get("strain_first_body_contact")
    if pairs is None:
        text = "Body-to-body contact: the pairs of bodies that touched were not recorded"
    elif pairs == 0:
        text = "Body-to-body contact: no two bodies touched during the loading"
    else:
        own = status.get("contact_own_bead_pairs")
        parts = [f"{beads} bead against bead"]
        if own is not None:
            parts.append(f"{own} a bond against one of its own beads (its free surface "
                         f"folded onto that bead)")
        parts.append("the others a bond against a third bead or a bond")
        text = (f"Body-to-body contact: {pairs} pairs of bodies touched during the loading "
                f"({', '.join(parts)})")
    if first is not None:
        text += (f", from ε = {100 * first:.3f} % on, at most "
                 f"{status.get('body_contacts_max', 0)} contact points at once")
    return text + ".\n\n"       # the erosion, when there is any, has a paragraph of its own


def wave_modulus(cfg: RunConfig, out: Path, analysis: dict) -> float | None:
    """ρ V0² of the initial state, GPa: V0 by time of flight at the analysis' frequency, ρ
    the sample's mean density (beads and cement by their areas over the cell's, voids
    empty). The paper's own pair is M0 = 12.6 GPa from the curve against ρ V_y0² = 14.95
    GPa (V_y0 = 2690 m/s, ρ = 2066 kg/m³)."""
    v0 = next((r.get("V_mps") for r in analysis.get("states", [])
               if r.get("name") == "initial"), None)
    path = out / "loading.h5"
    if v0 is None or not path.is_file():
        return None
    with h5py.File(path, "r") as f:
        c = f["curve"]
        if len(c["area"]) < 2:
            return None
        cell = cfg.cell.width * cfg.cell.height
        beads = float(c["packing_fraction"][1]) * cell
        cement = float(c["area"][1]) - beads
    rho = (cfg.beads.rho * beads + cfg.bonds.rho * cement) / cell
    return rho * v0**2 / 1e9


def summary(cfg: RunConfig, out: Path, analysis: dict) -> dict:
    """``summary.json``: the run's measured values (M0, the first plastic and damage
    strains, the states, the doublet, the anisotropy of an ``x`` loading) and the
    comparison with the paper."""
    info = analysis.get("loading", {})
    values = run_values(cfg, out, analysis)
    return {
        "run": cfg.name,
        "loading_status": loading_status(cfg, out),
        "M0_GPa": info.get("M0_GPa"),
        "M0_wave_GPa": wave_modulus(cfg, out, analysis),
        "strain_first_plastic": info.get("strain_first_plastic"),
        "strain_first_damage": info.get("strain_first_damage"),
        "states": [{k: r.get(k) for k in ("name", "strain", "d_ave", "thickness_mm", "V_mps",
                                          "dV_over_V", "d_macro", "wave_mesh")}
                   for r in analysis.get("states", [])],
        "doublet": [{k: r.get(k) for k in ("name", "strain", "dl", "dt", "dv", "error")}
                    for r in analysis.get("doublet", [])],
        **({"anisotropy": [{k: r.get(k) for k in ("name", "strain", "Vx_mps", "Vy_mps",
                                                 "d_ave_x", "d_ave_y")}
                           for r in analysis["anisotropy"]]} if "anisotropy" in analysis
           else {}),
        "comparison": comparison_rows(values),
        **({"shear": s} if (s := shear_summary(analysis)) else {}),
        **({"cycles": loading_cycle_table(out / "loading.h5", analysis.get("states", []))}
           if cfg.loading.cycles and (out / "loading.h5").is_file() else {}),
    }


def stage_resources(out: Path) -> dict[str, dict]:
    """What each stage of the run cost when it last ran (``DIR/resources.json``, written
    by the pipeline as each stage ends: the report's own stage is not in it yet). A stage
    not finished (a loading stopped from outside, which a resume continues) counts its
    attempts so far, with ``unfinished`` true."""
    from .pipeline import STAGE_NAMES, UNFINISHED, read_resources
    from .resources import StageResources

    table = read_resources(out)
    pending = table.get(UNFINISHED, {})
    costs = {}
    for n in STAGE_NAMES:
        if n == "report":
            continue
        if n in table:
            costs[n] = table[n]
        elif pending.get(n):
            parts = [StageResources(**a) for a in pending[n]]
            costs[n] = {**StageResources.combined(parts).as_dict(), "attempts": len(parts),
                        "unfinished": True}
    return costs


def resources_markdown(resources: dict[str, dict]) -> str:
    """A table of the stages' wall and CPU time and peak memory."""
    from .progress import format_duration
    from .resources import format_mib

    if not resources:
        return ""
    lines = ["", "## What the run cost", "",
             "Each stage when it last ran (a stage cached by a later run keeps its first "
             "figures; a resumed stage's figures add up its attempts, one killed by a signal "
             "that cannot be caught to its last record, at most 30 s before). Memory: "
             "resident sets sampled every second, summed over the run's processes (the "
             "driver, FreeFEM, the probe workers), and the largest single process.", "",
             "| stage | wall | CPU | peak memory, all processes | largest process |",
             "|---|---:|---:|---:|---:|"]
    for name, r in resources.items():
        n = r.get("attempts", 1)
        label = f"{name} ({n} attempts)" if n > 1 else name
        if r.get("unfinished"):
            label = f"{name} (not finished: {n} attempt{'s' if n > 1 else ''} so far)"
        lines.append(f"| {label} | {format_duration(r['wall_s'])} | "
                     f"{format_duration(r['cpu_s'])} | {format_mib(r['peak_tree_mib'])} | "
                     f"{format_mib(r['peak_process_mib'])} |")
    rs = list(resources.values())
    lines.append(f"| **all** | {format_duration(sum(r['wall_s'] for r in rs))} | "
                 f"{format_duration(sum(r['cpu_s'] for r in rs))} | "
                 f"{format_mib(max(r['peak_tree_mib'] for r in rs))} | "
                 f"{format_mib(max(r['peak_process_mib'] for r in rs))} |")
    return "\n".join(lines) + "\n"


FigureMaker = Callable[[RunConfig, Path, dict, Path], list[Path]]


def figure_makers(cfg: RunConfig, out: Path) -> dict[str, FigureMaker]:
    """Figure name → function making it from the run (imported lazily): the paper's, and
    those beyond it that the run has data for (cycles, S probes)."""
    from .figures import report_figures

    return report_figures.makers_for(cfg, out)


def report_stage(cfg: RunConfig, out: str | Path, reporter=None) -> Path:
    """Write ``DIR/report/``: the figures, ``summary.json``, ``summary.md``."""
    out = Path(out)
    rdir = out / "report"
    rdir.mkdir(parents=True, exist_ok=True)
    apath = out / "analysis.json"
    analysis = json.loads(apath.read_text()) if apath.is_file() else {}
    made, missing = [], []
    for name, maker in figure_makers(cfg, out).items():
        try:
            paths = maker(cfg, out, analysis, rdir)
        except FileNotFoundError as exc:
            missing.append((name, str(exc)))
            continue
        if paths:
            made.extend(paths)
        else:
            why = analysis.get("doublet_skipped") if "doublet" in name else None
            missing.append((name, why or "this run has no data for it"))
        if reporter is not None and paths:
            reporter.info(f"report: {name} → {', '.join(p.name for p in paths)}")
    summ = summary(cfg, out, analysis)
    summ["resources"] = stage_resources(out)
    summ["figures"] = [str(p.relative_to(rdir)) for p in made]
    summ["figures_not_made"] = [{"figure": n, "reason": r} for n, r in missing]
    atomic_write_text(rdir / "summary.json", json.dumps(summ, indent=2, default=float) + "\n")
    md = comparison_markdown(summ["comparison"], f"cemgran run '{cfg.name}' against the paper")
    if cfg.loading.axis == "x":
        # the paper's §2.5-3 numbers are of its compression along y
        md = md.replace("\n\n", "\n\n" + (
            "This run compresses along x. The rows from M0 to the doublet are the paper's "
            "compression along y (§2.5–3), set beside this run's values along x for scale, "
            "not like for like; the §4 rows are the paper's compression along x.\n\n"), 1)
    ls = summ["loading_status"]
    if not ls["completed"]:
        stop = (f"**The loading stopped at ε = {100 * ls['strain_reached']:.3f} % of "
                f"{100 * cfg.loading.final_strain:.3f} %** ({ls['reason']}); the states "
                "beyond were not computed.")
        md = md.replace("\n\n", f"\n\n{stop}\n\n", 1)
    if ls.get("eroded_area_mm2", 0) > 0:
        md = md.replace("\n\n", "\n\n" + (
            f"The loading eroded {ls['eroded_triangles']} triangles of crushed cement, "
            f"{ls['eroded_area_mm2']:.3g} mm² in all, from ε = "
            f"{100 * ls['strain_first_erosion']:.3f} % on (`curve/eroded_area` of "
            "`loading.h5`).\n\n"), 1)
    md = md.replace("\n\n", "\n\n" + contacts_markdown(ls) + crush_markdown(ls)
                    + crossing_markdown(ls) + fold_markdown(ls), 1)
    md += "\n" + states_markdown(analysis)
    if text := shear_markdown(analysis):
        md += "\n" + text + "\n"
    if summ.get("cycles"):
        md += "\n" + cycles_markdown(summ["cycles"]) + "\n"
    if note := doublet_mesh_markdown(analysis):
        md += "\n" + note
    md += resources_markdown(summ["resources"])
    if made:
        md += "\n## Figures\n\n" + "\n".join(f"- [{p.name}]({p.relative_to(rdir)})"
                                                for p in made if p.suffix == ".png") + "\n"
    if missing:
        md += "\n## Figures not made\n\n" + "\n".join(f"- {n}: {r}" for n, r in missing) + "\n"
    path = atomic_write_text(rdir / "summary.md", md)
    return path
