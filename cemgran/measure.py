"""The measurement stage: velocities, macroscopic damage, doublet dv/v and anisotropy of a run.

Reads the run directory (``loading.h5``, ``packing.h5``, ``probes/*/probe.h5``) and
writes ``DIR/analysis.json``:

- ``states``: per probed state at the lowest frequency (the paper's 0.15 MHz), along the
  loading axis: time of flight of the summed trace (first peak, minus the source's first
  peak), its statistics over the receivers, the thickness, V, dV/V against the initial
  state probed on the same kind of wave mesh (``V0_mps``, ``reference_wave_mesh``; a
  state whose graded re-mesh bamg refused has its own reference, :func:`cemgran.probing.
  reference_tasks`), d_ave (from the loading curve), d_macro of eq. (1) and d_macro / d_ave;
- ``doublet``: the δv = δl − δt series at the highest frequency (the paper's 1.5 MHz)
  over consecutive states, accumulated back to the initial state (Figure 14);
- ``anisotropy``: when both directions were probed, Vx, Vy and the average damage of the
  x-bonds and y-bonds (section 4, Figures 15d and 16);
- ``shear``: when S probes were run (``probe.polarisations``), per state, direction and
  frequency: Vs by the S picker (:func:`shear_time_of_flight`), Vp of the P probe beside
  it, Vp/Vs, and the shear macroscopic damage d_macro,S = 1 − μ/μ0 (:func:`shear_table`,
  ``docs/shear-waves.md``).

Only P probes enter ``states``, ``doublet`` and ``anisotropy``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np

from . import damage, dvv
from .config import RunConfig
from .probing import read_probe, reference_label, summed_trace, wave_mesh_label
from .store import atomic_write_text


def discover_probes(out: Path) -> list[dict]:
    """Every finished probe of the run: ``{path, state, frequency_MHz, direction, strain,
    reference}`` (``reference``: the wave-mesh kind of a reference probe of the initial
    state, None for the probe of a state)."""
    found = []
    for path in sorted((out / "probes").glob("*/probe.h5")):
        with h5py.File(path, "r") as f:
            a = f.attrs
            found.append({"path": path, "state": str(a["state"]),
                          "frequency_MHz": float(a["frequency_MHz"]),
                          "direction": str(a["direction"]), "strain": float(a["strain"]),
                          "polarisation": str(a.get("polarisation", "P")),
                          "reference": reference_label(path)})
    return found


def select_probes(probes: list[dict], direction: str | None = None,
                  frequency: float | None = None, references: bool = False,
                  polarisation: str = "P") -> list[dict]:
    """The probes along ``direction`` at ``frequency`` (None: any) of ``polarisation``
    (``"P"`` or ``"S"``), in loading order: those of the states, or with ``references`` the
    reference probes of the initial state."""
    return sorted((p for p in probes
                   if (direction is None or p["direction"] == direction)
                   and (frequency is None or math.isclose(p["frequency_MHz"], frequency))
                   and p.get("polarisation", "P") == polarisation
                   and (p.get("reference") is not None) == references),
                  key=lambda p: p["strain"])


def probe_velocity(rec: dict, threshold: float = 0.5, half_window: float = 0.125) -> dict:
    """Time of flight and velocity of one probe, from the summed trace and per receiver.

    Peaks are refined by a least-squares parabola over ±``half_window`` pulse periods.
    Each receiver's peak is searched within half a period of the summed trace's (the
    coherent arrival), so a strong coda peak on one receiver is not taken for it.

    Returns
    -------
    dict
        ``tof_us`` (summed trace), ``tof_mean_us``, ``tof_std_us``, ``n_receivers``,
        ``thickness_mm``, ``V_mps`` (summed), ``V_stats_mps`` (thickness / mean tof).
    """
    t, src = rec["time"], rec["source"]
    th = float(rec["attrs"]["thickness_mm"])
    hw = half_window / float(rec["attrs"]["frequency_MHz"])
    summed = summed_trace(rec["traces"], rec["receiver_region"])
    tof = dvv.time_of_flight(summed, t, src, threshold, hw)
    arrival = float(dvv.first_peak_times(summed, t, threshold, hw)[0])
    on = np.any(rec["traces"] != 0, axis=1)
    stats = dvv.tof_statistics(rec["traces"][on], t, src, threshold, hw,
                               guide_us=arrival,
                               search_us=0.5 / float(rec["attrs"]["frequency_MHz"]))
    return {"tof_us": tof, "tof_mean_us": stats["mean"], "tof_std_us": stats["std"],
            "n_receivers": stats["n"], "thickness_mm": th,
            "V_mps": 1e3 * dvv.velocity(th, tof),
            "V_stats_mps": 1e3 * dvv.velocity(th, stats["mean"])}


def _loading_info(out: Path) -> dict:
    """Curve and per-state data of ``loading.h5`` (empty when loading has not run). The
    curve is the monotonic loading's rows (:func:`cemgran.cycles.loading_rows`): the
    readers interpolate along its strain, which goes back and forth inside a cycle."""
    from .cycles import loading_rows

    path = out / "loading.h5"
    if not path.is_file():
        return {}
    with h5py.File(path, "r") as f:
        on = loading_rows(f["curve"])
        # the per-step columns have no initial row: their mask is the steps' part
        info = {k: (a := f["curve"][k][()])[on[len(on) - len(a):]] for k in f["curve"]}
        info["attrs"] = {k: (v.item() if isinstance(v, np.generic) else v)
                         for k, v in f.attrs.items()}
        info["states"] = {}
        for name, g in f.get("states", {}).items():
            info["states"][name] = {"strain": float(g.attrs["strain"]),
                                    "bond_damage": g["bond_damage"][()]
                                    if "bond_damage" in g else None}
    return info


def d_ave_at(info: dict, strain: float) -> float:
    """d_ave of the loading curve at ``strain`` (linear interpolation; 0 without loading)."""
    if not info:
        return 0.0
    return float(np.interp(strain, info["strain"], info["d_ave"]))


def area_at(info: dict, strain: float, default: float) -> float:
    """|D_t| of the loading curve at ``strain``, mm²."""
    if not info or "area" not in info:
        return default
    return float(np.interp(strain, info["strain"], info["area"]))


def _bond_angles(out: Path) -> np.ndarray | None:
    path = out / "packing.h5"
    if not path.is_file():
        return None
    with h5py.File(path, "r") as f:
        return f["bonds/angle"][()] if "bonds/angle" in f else None


def velocity_table(cfg: RunConfig, probes: list[dict], info: dict, direction: str,
                   frequency: float) -> list[dict]:
    """Per state: V, dV/V, d_ave, d_macro (eq. 1) from the time of flight at ``frequency``."""
    chosen = select_probes(probes, direction, frequency)
    rows = []
    for p in chosen:
        rec = read_probe(p["path"])
        v = probe_velocity(rec, cfg.dvv.tof_threshold, cfg.dvv.tof_half_window)
        rows.append({"name": p["state"], "strain": p["strain"],
                     "d_ave": d_ave_at(info, p["strain"]),
                     "wave_mesh": wave_mesh_label(rec["attrs"]), **v})
    if rows and rows[0]["strain"] == 0:
        # The initial state on each kind of wave mesh: a state is compared with the one
        # probed on its own kind (a coarser mesh alone lowers V by about 2 %).
        initial = {rows[0]["wave_mesh"]: (rows[0]["V_mps"], rows[0]["V_stats_mps"])}
        for p in select_probes(probes, direction, frequency, references=True):
            v = probe_velocity(read_probe(p["path"]), cfg.dvv.tof_threshold,
                               cfg.dvv.tof_half_window)
            initial.setdefault(p["reference"], (v["V_mps"], v["V_stats_mps"]))
        along = direction == cfg.loading.axis
        for r in rows:
            kind = r["wave_mesh"] if r["wave_mesh"] in initial else rows[0]["wave_mesh"]
            v0, v0s = initial[kind]
            r["V0_mps"], r["reference_wave_mesh"] = v0, kind
            r["dV_over_V"] = r["V_mps"] / v0 - 1
            r["dV_over_V_stats"] = r["V_stats_mps"] / v0s - 1
            # Eq. (1) assumes the density rises as 1/(1-ε): true along the loading axis only.
            eps = r["strain"] if along else 0.0
            r["d_macro"] = float(damage.d_macro(r["V_mps"], v0, eps))
            r["d_macro_over_d_ave"] = (r["d_macro"] / r["d_ave"] if r["d_ave"] > 0
                                       else None)
    return rows


def reference_velocities(rows: list[dict]) -> dict[str, float]:
    """Kind of wave mesh → V0 (m/s) of the initial state's references that the states of a
    :func:`velocity_table` were compared with, the first state's own kind left out."""
    first = rows[0].get("wave_mesh") if rows else None
    return {r["reference_wave_mesh"]: r["V0_mps"] for r in rows
            if r.get("reference_wave_mesh") not in (None, first)}


class DoubletSkipped(ValueError):
    """The records are too short for one moving window: the run has no doublet."""


# Largest |dv/v| between two consecutive states that the doublet's guide searches: the
# paper's sample loses 7 % of its velocity over 1.58 %, several per cent of it between two
# stored states at the onset of damage.
DOUBLET_MAX_DVV = 0.25


def doublet_table(cfg: RunConfig, probes: list[dict], direction: str, frequency: float
                  ) -> list[dict]:
    """The doublet (MWCS) δv = δl − δt series over consecutive states (Figure 14).

    Raises :class:`DoubletSkipped` when the records are shorter than the MWCS window.
    """
    chosen = select_probes(probes, direction, frequency)
    if len(chosen) < 2:
        return []
    recs = [read_probe(p["path"]) for p in chosen]
    # The automatic record length follows each state's thickness: compare the common part.
    n = min(len(r["time"]) for r in recs)
    dts = [float(r["time"][1] - r["time"][0]) for r in recs]
    if max(dts) - min(dts) > 1e-9 * max(dts):
        raise ValueError(f"doublet: the probes at {frequency} MHz have different time steps "
                         f"{sorted(set(dts))} µs; set probe.dt_us to compare them")
    for r in recs:
        r["time"], r["traces"] = r["time"][:n], r["traces"][:, :n]
    t = recs[0]["time"]
    d = cfg.dvv
    # Only receivers that touch a bead in every state carry a signal to compare.
    on = np.all([np.any(r["traces"] != 0, axis=1) for r in recs], axis=0)
    tmax = d.tmax_us if d.tmax_us > 0 else float(t[-1])
    fmax = min(d.mwcs_fmax_MHz, 2.0 * frequency)
    fmin = min(d.mwcs_fmin_MHz, 0.5 * frequency)
    window = max(d.mwcs_window_us, 4.0 / frequency)
    step = max(d.mwcs_step_us, window / 4)
    tmin = max(d.tmin_us, float(t[0]))
    if tmax - tmin < window:
        # a short record (a block has no coda): no window to compare, not a failed run
        raise DoubletSkipped(f"doublet at {frequency:g} MHz skipped: the records' "
                             f"[{tmin:.3g}, {tmax:.3g}] µs are shorter than the MWCS window "
                             f"{window:.3g} µs (set probe.duration_us or dvv.mwcs_window_us)")
    rows = dvv.doublet_series(
        {p["state"]: r["traces"][on] for p, r in zip(chosen, recs)},
        [p["strain"] for p in chosen], [float(r["attrs"]["thickness_mm"]) for r in recs],
        t, method="mwcs", window=window, step=step, fmin=fmin, fmax=fmax,
        smoothing=d.mwcs_smoothing, min_coherence=d.mwcs_min_coherence,
        tmin=tmin, tmax=tmax, max_dvv=DOUBLET_MAX_DVV)
    return [{"name": r["state"], "strain": r["strain"], "dl": r["dl"], "dt": r["dt"],
             "dv": r["dv"], "dv_linear": r["dv_linear"], "error": r["error"],
             "pair_dv": r["pair_dv"], "pair_error": r["pair_error"]} for r in rows]


def anisotropy_table(cfg: RunConfig, probes: list[dict], info: dict, out: Path,
                     frequency: float) -> list[dict]:
    """Vx, Vy and x-/y-bond damage per state where both directions were probed."""
    vx = {r["name"]: r for r in velocity_table(cfg, probes, info, "x", frequency)}
    vy = {r["name"]: r for r in velocity_table(cfg, probes, info, "y", frequency)}
    angles = _bond_angles(out)
    area0 = cfg.cell.width * cfg.cell.height
    rows = []
    for name in sorted(set(vx) & set(vy), key=lambda n: vx[n]["strain"]):
        strain = vx[name]["strain"]
        row = {"name": name, "strain": strain, "Vx_mps": vx[name]["V_mps"],
               "Vy_mps": vy[name]["V_mps"], "dVx_over_Vx": vx[name].get("dV_over_V"),
               "dVy_over_Vy": vy[name].get("dV_over_V"), "d_ave_x": 0.0, "d_ave_y": 0.0,
               "wave_mesh_x": vx[name].get("wave_mesh"), "wave_mesh_y": vy[name].get("wave_mesh")}
        st = info.get("states", {}).get(name) if info else None
        if st is not None and st["bond_damage"] is not None and angles is not None:
            area = area_at(info, strain, area0)
            row["d_ave_x"], row["d_ave_y"] = damage.class_damage(st["bond_damage"], angles,
                                                                 area)
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- shear waves

# The S picker searches from this many pulse periods after the P-converted arrival's first
# peak: past the end of that lobe (a quarter period), so that a precursor of the source's
# polarity is not picked, while an S arrival that follows the P one by more than a quarter
# period stays in the search (on the paper's 10 mm at 0.15 MHz, Vp/Vs ≈ 1.7 puts them
# 0.4 period apart).
SHEAR_GUARD_PERIODS = 0.25
# ... and ends where a P wave reflected twice (down, up, down: 3 P transits) can first come
# back, a quarter period after its first peak: before it the record holds direct and
# scattered arrivals only, not the louder coda. Vp/Vs up to 3 is measurable.
SHEAR_SEARCH_P_TRANSITS = 3.0
# Within that window the S arrival is the largest lobe of the source's polarity (threshold
# 1): the direct S wave doubles on the clamped wall, the converted and scattered waves do
# not add up along it. A lower threshold takes the first lobe above that fraction of it,
# which on an emergent arrival (two bumps of similar height) flips from one bump to the
# other between states: on `small` along x at 1.5 MHz, 0.5 gave 1449 m/s at the initial
# state and 1319 m/s at the next, 1 gives 1325 and 1319 m/s.
SHEAR_THRESHOLD = 1.0


def shear_time_of_flight(trace, time_us, source, frequency_MHz: float,
                         p_tof_us: float | None = None,
                         threshold: float = SHEAR_THRESHOLD,
                         half_window: float = 0.125,
                         guard_periods: float = SHEAR_GUARD_PERIODS,
                         p_transits: float = SHEAR_SEARCH_P_TRANSITS) -> dict:
    """Time of flight of the S arrival on a σ_xy trace, robust to a P-converted precursor.

    In a heterogeneous sample part of the S pulse converts to P at the interfaces and
    arrives first, at the P speed. The S arrival is picked as:

    1. the search starts at t_src + ``p_tof_us`` + ``guard_periods``/f, t_src the source's
       first peak: after the first lobe of a precursor travelling at the P speed; it ends
       at t_src + ``p_transits`` · ``p_tof_us`` + ``guard_periods``/f, before a P wave
       reflected on both walls can come back (with no ``p_tof_us``, the whole record);
    2. the first local maximum of sign(source) · trace there, i.e. a lobe of the source's
       polarity (a direct S wave arrives on the clamped wall with the polarity of the
       source), whose amplitude reaches ``threshold`` times the largest such lobe of the
       search (by default 1: the largest lobe);
    3. refined by a least-squares parabola over ±``half_window`` periods, on the trace
       itself (not cut at the search's start);
    4. minus t_src.

    A precursor lobe of the source's polarity that peaks before the search starts is left
    out whatever its amplitude; an opposite-polarity precursor is left out by its sign, its
    second lobe (of the source's polarity, half a period later) by the threshold as long
    as it is below ``threshold`` times the S arrival. The S arrival must peak within the
    search: tof_S − tof_P > ``guard_periods``/f and Vp/Vs < ``p_transits``.

    Parameters
    ----------
    trace : array (nt,)
        σ_xy received (e.g. the summed trace of an S probe), MPa.
    time_us : array (nt,)
        Uniform sample times, µs.
    source : array (nt,)
        The applied σ_xy, MPa, on the same time axis.
    frequency_MHz : float
        Pulse frequency f, MHz.
    p_tof_us : float, optional
        P time of flight of the same state, direction and frequency, µs.
    threshold : float
        In (0, 1]: fraction of the largest same-polarity lobe of the search
        (:data:`SHEAR_THRESHOLD`).
    half_window : float
        Half-width of the refining parabola, pulse periods.
    guard_periods : float
        >= 0: where the search starts after the P arrival (and ends after the
        ``p_transits``-th P transit), pulse periods.
    p_transits : float
        > 1: the search ends after this many P times of flight.

    Returns
    -------
    dict
        ``tof_us`` (the S time of flight), ``search_start_us`` and ``search_end_us``
        (lapse times where the search started and ended), ``amplitude`` (the picked lobe,
        MPa, signed as the source).

    Raises
    ------
    ValueError
        For a bad parameter, or when the trace holds no lobe of the source's polarity
        after the search's start.
    """
    t = np.asarray(time_us, float)
    x = np.asarray(trace, float)
    src = np.asarray(source, float)
    if x.shape != t.shape or src.shape != t.shape or t.ndim != 1 or len(t) < 3:
        raise ValueError(f"trace {x.shape}, source {src.shape}, time_us {t.shape}: expected "
                         "three equal 1-D arrays of at least 3 samples")
    if not (frequency_MHz > 0 and math.isfinite(frequency_MHz)):
        raise ValueError(f"frequency_MHz = {frequency_MHz!r} is invalid; allowed: > 0 MHz")
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold = {threshold!r} is invalid; allowed: 0 < threshold <= 1")
    if not guard_periods >= 0:
        raise ValueError(f"guard_periods = {guard_periods!r} is invalid; allowed: >= 0")
    if p_tof_us is not None and not (math.isfinite(p_tof_us) and p_tof_us > 0):
        raise ValueError(f"p_tof_us = {p_tof_us!r} is invalid; allowed: > 0 µs, or None")
    if not p_transits > 1:
        raise ValueError(f"p_transits = {p_transits!r} is invalid; allowed: > 1")
    f = float(frequency_MHz)
    hw = half_window / f
    t_src = float(dvv.first_peak_times(src, t, 0.5, hw)[0])     # the P rule's source peak
    if not math.isfinite(t_src):
        raise ValueError("source is identically zero: no first peak")
    sign = float(np.sign(src[int(np.argmin(np.abs(t - t_src)))])) or 1.0
    if p_tof_us is None:
        start, end = float(t[0]), float(t[-1])
    else:
        start = t_src + p_tof_us + guard_periods / f
        end = t_src + p_transits * p_tof_us + guard_periods / f
    y = sign * x
    search = (t >= start) & (t <= end)
    top = float(y[search].max()) if search.any() else 0.0
    if not top > 0:
        raise ValueError(f"no arrival of the source's polarity between {start:.4g} and "
                         f"{end:.4g} µs (the record ends at {t[-1]:.4g} µs)")
    peak = np.zeros(len(y), dtype=bool)
    peak[1:-1] = (y[1:-1] >= y[:-2]) & (y[1:-1] > y[2:])
    cand = np.flatnonzero(peak & search & (y >= threshold * top))
    i = int(cand[0]) if len(cand) else int(np.flatnonzero(search)[np.argmax(y[search])])
    tc = float(t[i])
    for _ in range(3):
        m = np.abs(t - tc) <= max(hw, 1.5 * (t[1] - t[0]))
        a2, a1, _a0 = np.polyfit(t[m] - tc, y[m], 2)
        if a2 >= 0:             # no maximum to refine (a flat top): keep the sample
            break
        tc = tc - a1 / (2 * a2)
    return {"tof_us": tc - t_src, "search_start_us": start, "search_end_us": end,
            "amplitude": sign * float(y[i])}


def shear_table(cfg: RunConfig, probes: list[dict], info: dict, direction: str,
                frequency: float) -> list[dict]:
    """Per state, the S probe along ``direction`` at ``frequency`` beside its P probe.

    Vs is the sample's thickness over the S time of flight of the summed σ_xy trace
    (:func:`shear_time_of_flight`, searched after the P arrival of the P probe of the same
    state when there is one); Vp that of :func:`velocity_table`. The shear macroscopic
    damage is eq. (1) written for μ = ρ Vs² (:func:`cemgran.damage.d_macro_shear`),
    against the initial state's S probe on the same kind of wave mesh.

    Returns
    -------
    list of dict
        ``name``, ``strain``, ``direction``, ``frequency_MHz``, ``thickness_mm``,
        ``tof_S_us``, ``search_start_us``, ``search_end_us``, ``Vs_mps``, ``Vs0_mps``,
        ``dVs_over_Vs``, ``d_macro_S``, ``Vp_mps``, ``d_macro`` (P, eq. 1), ``Vp_over_Vs``
        (None without a P probe), ``d_ave``, ``wave_mesh``, ``reference_wave_mesh``.
    """
    p_rows = {r["name"]: r for r in velocity_table(cfg, probes, info, direction, frequency)}
    d = cfg.dvv
    rows = []

    def measure(p: dict) -> dict:
        rec = read_probe(p["path"])
        th = float(rec["attrs"]["thickness_mm"])
        prow = p_rows.get(p["state"]) if p.get("reference") is None else None
        ptof = prow["tof_us"] if prow else None
        pick = shear_time_of_flight(summed_trace(rec["traces"], rec["receiver_region"]),
                                    rec["time"], rec["source"], frequency, ptof,
                                    half_window=d.tof_half_window)
        return {"thickness_mm": th, "tof_S_us": pick["tof_us"],
                "search_start_us": pick["search_start_us"],
                "search_end_us": pick["search_end_us"],
                "Vs_mps": 1e3 * dvv.velocity(th, pick["tof_us"]),
                "wave_mesh": wave_mesh_label(rec["attrs"]), "P": prow}

    for p in select_probes(probes, direction, frequency, polarisation="S"):
        m = measure(p)
        prow = m.pop("P")
        row = {"name": p["state"], "strain": p["strain"], "direction": direction,
               "frequency_MHz": float(frequency), "d_ave": d_ave_at(info, p["strain"]), **m,
               "Vp_mps": prow["V_mps"] if prow else None,
               "d_macro": prow.get("d_macro") if prow else None}
        row["Vp_over_Vs"] = row["Vp_mps"] / row["Vs_mps"] if prow else None
        rows.append(row)
    if rows and rows[0]["strain"] == 0:
        initial = {rows[0]["wave_mesh"]: rows[0]["Vs_mps"]}
        for p in select_probes(probes, direction, frequency, references=True,
                               polarisation="S"):
            initial.setdefault(p["reference"], measure(p)["Vs_mps"])
        along = direction == cfg.loading.axis
        for r in rows:
            kind = r["wave_mesh"] if r["wave_mesh"] in initial else rows[0]["wave_mesh"]
            r["Vs0_mps"], r["reference_wave_mesh"] = initial[kind], kind
            r["dVs_over_Vs"] = r["Vs_mps"] / r["Vs0_mps"] - 1
            # the density rule of the P table's eq. (1), so that the two damages compare
            r["d_macro_S"] = float(damage.d_macro_shear(r["Vs_mps"], r["Vs0_mps"],
                                                        r["strain"] if along else 0.0))
    return rows


# Units of the shear rows' numbers (:func:`shear_summary`); the others are fractions.
SHEAR_UNITS = {"strain": "1", "frequency_MHz": "MHz", "thickness_mm": "mm", "tof_S_us": "us",
               "Vs_mps": "m/s", "Vs0_mps": "m/s", "Vp_mps": "m/s", "Vp_over_Vs": "1",
               "dVs_over_Vs": "1", "d_macro_S": "1", "d_macro": "1", "d_ave": "1"}


def shear_summary(analysis: dict) -> dict | None:
    """The shear-wave part of ``summary.json``: ``rows`` (per state, direction and
    frequency: Vs, Vp, Vp/Vs, d_macro,S beside d_macro and d_ave) and ``units``; None when
    the run has no S probe."""
    rows = analysis.get("shear") or []
    if not rows:
        return None
    keys = ("name", "direction", "frequency_MHz", "strain", "Vs_mps", "Vp_mps", "Vp_over_Vs",
            "dVs_over_Vs", "d_macro_S", "d_macro", "d_ave", "wave_mesh")
    return {"rows": [{k: r.get(k) for k in keys} for r in rows],
            "units": {k: SHEAR_UNITS[k] for k in keys if k in SHEAR_UNITS}}


def shear_markdown(analysis: dict) -> str:
    """The shear-wave table of the report (Markdown), empty without S probes."""
    rows = analysis.get("shear") or []
    if not rows:
        return ""

    def num(v, fmt: str, scale: float = 1.0) -> str:
        return "—" if v is None else format(scale * v, fmt)

    out = ["## Shear waves (Vs by the S picker, Vp/Vs, d_macro,S = 1 − μ/μ0)", "",
           "| state | direction | f (MHz) | strain (%) | Vs (m/s) | Vp (m/s) | Vp/Vs | "
           "dVs/Vs (%) | d_macro,S (%) | d_macro (%) | d_ave (%) |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r['name']} | {r['direction']} | {r['frequency_MHz']:g} | "
                   f"{100 * r['strain']:.3f} | {r['Vs_mps']:.1f} | {num(r['Vp_mps'], '.1f')} | "
                   f"{num(r['Vp_over_Vs'], '.4f')} | {num(r.get('dVs_over_Vs'), '.3f', 100)} | "
                   f"{num(r.get('d_macro_S'), '.3f', 100)} | "
                   f"{num(r.get('d_macro'), '.3f', 100)} | {num(r['d_ave'], '.3f', 100)} |")
    return "\n".join(out) + "\n"


def measure_stage(cfg: RunConfig, out: str | Path, reporter=None) -> Path:
    """Measure every probe of the run and write ``DIR/analysis.json``."""
    out = Path(out)
    probes = discover_probes(out)
    if not any(p["polarisation"] == "P" for p in probes):
        raise FileNotFoundError(f"no P probe in {out / 'probes'}: run `cemgran probe` first "
                                "(probe.polarisations must hold \"P\")")
    info = _loading_info(out)
    freqs = sorted({p["frequency_MHz"] for p in probes if p["polarisation"] == "P"})
    dirs = sorted({p["direction"] for p in probes if p["polarisation"] == "P"})
    axis = cfg.loading.axis if cfg.loading.axis in dirs else dirs[0]
    f_lo, f_hi = freqs[0], freqs[-1]
    result = {
        "tof_frequency_MHz": f_lo, "doublet_frequency_MHz": f_hi, "direction": axis,
        "loading": {k: info["attrs"].get(k) for k in ("M0_GPa", "strain_first_plastic",
                                                       "strain_first_damage")} if info else {},
        "states": velocity_table(cfg, probes, info, axis, f_lo),
        "doublet": [],
        # The time of flight of the doublet's own pulses, which the paper sets beside the
        # doublet in Figure 14b ("from the same dynamic simulations").
        "states_doublet_frequency": (velocity_table(cfg, probes, info, axis, f_hi)
                                     if f_hi != f_lo else []),
    }
    try:
        result["doublet"] = doublet_table(cfg, probes, axis, f_hi)
    except (DoubletSkipped, ValueError) as exc:
        # a pair MWCS cannot measure (a change beyond its search, no coherent window)
        # leaves the doublet out of the report, with the reason; the rest is measured
        result["doublet_skipped"] = f"doublet at {f_hi:g} MHz skipped: {exc}" \
            if not isinstance(exc, DoubletSkipped) else str(exc)
        if reporter is not None:
            reporter.info(f"measure: WARNING: {exc}")
    if {"x", "y"} <= set(dirs):
        result["anisotropy"] = anisotropy_table(cfg, probes, info, out, f_lo)
    shear = sorted({(p["direction"], p["frequency_MHz"]) for p in probes
                    if p["polarisation"] == "S" and p["reference"] is None})
    if shear:
        result["shear"] = [r for d, f in shear for r in shear_table(cfg, probes, info, d, f)]
    if reporter is not None:
        for r in result["states"]:
            reporter.info(f"measure: {r['name']:>8} strain={100 * r['strain']:.3f}% "
                          f"V={r['V_mps']:.0f} m/s dV/V={100 * r.get('dV_over_V', 0):+.2f}% "
                          f"d_macro={r.get('d_macro', float('nan')):.4f}")
    path = out / "analysis.json"
    atomic_write_text(path, json.dumps(_plain(result), indent=2) + "\n")
    return path


def _plain(obj):
    """JSON-ready: numpy scalars to Python, non-finite to None."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
