"""cemgran's dv/v beside MSNoise's MWCS and SeisMIC's stretching, on the same records.

Needs the optional ``[peers]`` extra (SeisMIC, MSNoise; SeisMIC's logging imports
mpi4py); a peer that is not installed is skipped. Not a test dependency.

Synthetic codas (25 MHz, 4000 samples = 160 µs, band 0.75-2.25 MHz, lapse window
5-150 µs; the currents are the reference stretched exactly, by a quintic spline, with
|dv/v| <= 0.5 %, plus band-limited noise 10 % of the coda's rms):

* **stretching**: one noise-free reference and ``--ntr`` noisy currents (SeisMIC's own
  use, a reference stack against many days), 1001 trial stretches over ±5 %, SeisMIC's
  ``time_stretch_estimate`` (``sides="single"``, its dv/v is minus its stretch, a log
  ratio: converted exactly with ``cemgran.dvv.convert_dvv``) against
  ``cemgran.dvv.stretching_batch`` (grid, then Newton refinement and Weaver errors),
  without and with cemgran's zero-phase band-pass (SeisMIC does not filter);
* **MWCS**: ``--ntr`` pairs, each with its own reference, 4 µs windows every 1 µs,
  smoothing 5 bins, MSNoise's ``move2obspy.mwcs`` per pair then its dt/t step (obspy's
  ``linear_regression`` through the origin weighted by 1/error, windows of coherence
  >= 0.5 and |dt| <= 1 µs; its -dt/t belongs to the window centres: converted exactly
  from ``"dt_over_t_mid"``), against ``cemgran.dvv.mwcs_batch``. MSNoise is timed on
  ``--subset`` pairs and scaled (its cost per pair is constant).

``--probes FILE ...``: cemgran's stretching and MWCS, SeisMIC's stretching and MSNoise's
MWCS on the summed traces of consecutive probe.h5 files (µs, MHz), printed pair by pair.

Errors are against the truth in cemgran's definition (v_cur/v_ref - 1). Times are the
median CPU time (process time, every thread) of ``--runs`` runs; "ratio" is the peer's
time over cemgran's.

Run: ``.venv/bin/python benchmarks/bench_dvv_peers.py [--quick] [--probes a.h5 b.h5 ...]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

import numpy as np
import scipy.interpolate
import scipy.signal

from cemgran import dvv

FS = 25.0                           # MHz
NT = 4000                           # samples (160 µs)
BAND = (0.75, 2.25)                 # MHz
TMIN, TMAX = 5.0, 150.0             # µs
WINDOW, STEP = 4.0, 1.0             # µs
MAX_STRETCH, N_STRETCH = 0.05, 1001


def _coda(rng: np.random.Generator, n: int) -> np.ndarray:
    t = np.arange(NT) / FS
    sos = scipy.signal.butter(4, BAND, "bandpass", fs=FS, output="sos")
    x = scipy.signal.sosfiltfilt(sos, rng.standard_normal((n, NT + 400)), axis=1)[:, :NT]
    return x * np.exp(-t / 60) * (1 - np.exp(-(t / 2) ** 2))


def _stretch(ref: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """cur(t) = ref(t (1 + eps)) for each eps, by a quintic interpolating spline."""
    t = np.arange(NT) / FS
    refs = np.broadcast_to(ref, (len(eps), NT))
    return np.array([scipy.interpolate.make_interp_spline(t, r, k=5)(
        np.clip(t * (1 + e), 0, t[-1])) for r, e in zip(refs, eps)])


def _noise(rng: np.random.Generator, like: np.ndarray, level: float) -> np.ndarray:
    n = _coda(rng, like.shape[0]) if like.ndim == 2 else _coda(rng, 1)[0]
    return level * np.std(like) / np.std(n) * n


def codas_single_reference(ntr: int, seed: int = 1, noise: float = 0.1):
    """A noise-free reference (a stack, in practice) and noisy stretched currents: noise
    on the one reference would be an error common to every current."""
    rng = np.random.default_rng(seed)
    ref = _coda(rng, 1)[0]
    eps = rng.uniform(-0.005, 0.005, ntr)
    cur = _stretch(ref, eps) + _noise(rng, np.zeros((ntr, NT)) + ref, noise)
    return ref, cur, eps


def codas_pairs(ntr: int, seed: int = 2, noise: float = 0.1):
    rng = np.random.default_rng(seed)
    ref0 = _coda(rng, ntr)
    eps = rng.uniform(-0.005, 0.005, ntr)
    cur = np.array([_stretch(r, [e])[0] for r, e in zip(ref0, eps)])
    return ref0 + _noise(rng, ref0, noise), cur + _noise(rng, cur, noise), eps


def cpu_median(fn, runs: int):
    ts, out = [], None
    for _ in range(runs):
        c0 = time.process_time()
        out = fn()
        ts.append(time.process_time() - c0)
    return statistics.median(ts), out


# ----------------------------------------------------------------------------- peers


def seismic_stretching(ref: np.ndarray, cur: np.ndarray, fs: float = FS, tmin: float = TMIN,
                       tmax: float = TMAX) -> np.ndarray | None:
    """SeisMIC's stretching, its dv/v (minus its stretch, a log ratio) as v ratio - 1.

    SeisMIC stretches about the first sample: the records must start at lapse time 0.
    """
    try:
        from seismic.monitor.stretch_mod import time_stretch_estimate
    except ImportError:
        return None
    tw = [np.arange(round(tmin * fs), round(tmax * fs) + 1)]
    d = time_stretch_estimate(cur, ref_trc=ref, tw=tw, stretch_range=MAX_STRETCH,
                              stretch_steps=N_STRETCH, sides="single")
    log_dvv = -np.asarray(d["value"], float).ravel()
    return np.asarray(dvv.convert_dvv(log_dvv, "ratio", source="log")[0])


def msnoise_mwcs(ref: np.ndarray, cur: np.ndarray, fs: float = FS, tmin: float = TMIN,
                 tmax: float = TMAX, band: tuple[float, float] = BAND, window: float = WINDOW,
                 step: float = STEP, t0: float = 0.0) -> tuple[float, float] | None:
    """MSNoise's MWCS of one pair and its dt/t regression; dv/v as v ratio - 1."""
    try:
        from msnoise.move2obspy import mwcs
        from obspy.signal.regression import linear_regression
    except ImportError:
        return None
    i0, i1 = round((tmin - t0) * fs), round((tmax - t0) * fs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = np.asarray(mwcs(cur[i0:i1 + 1], ref[i0:i1 + 1], band[0], band[1], fs,
                              t0 + i0 / fs, window, step, smoothing_half_win=5))
    t, dt, err, coh = out[:, 0], out[:, 1], out[:, 2], out[:, 3]
    ok = (coh >= 0.5) & (np.abs(dt) <= window / 4) & (err > 0)
    with warnings.catch_warnings():               # one window: no error estimate (inf)
        warnings.simplefilter("ignore")
        m, em = linear_regression(t[ok], dt[ok], 1.0 / err[ok], intercept_origin=True)
    v, e = dvv.convert_dvv(-m, "ratio", em, source="dt_over_t_mid")
    return float(v), float(e)


# ----------------------------------------------------------------------------- report


def _row(name: str, cpu: float, ref_cpu: float, err: np.ndarray | None,
         reported: np.ndarray | None = None) -> str:
    if err is None:
        return f"{name:<46}{cpu:>9.2f}{cpu / ref_cpu:>8.2f}"
    e = np.asarray(err)
    rep = "" if reported is None else f"{np.median(reported):>11.2e}"
    return (f"{name:<46}{cpu:>9.2f}{cpu / ref_cpu:>8.2f}{np.median(np.abs(e)):>11.2e}"
            f"{np.median(e):>+11.2e}{rep}")


HEAD = (f"{'':<46}{'cpu (s)':>9}{'ratio':>8}{'med|err|':>11}{'med err':>11}"
        f"{'med σ':>11}")


def bench_stretching(ntr: int, runs: int) -> None:
    ref, cur, eps = codas_single_reference(ntr)
    kw = {"tmin": TMIN, "tmax": TMAX, "max_stretch": MAX_STRETCH, "n_stretch": N_STRETCH,
          "fmin": BAND[0], "fmax": BAND[1]}
    c_raw, o_raw = cpu_median(lambda: dvv.stretching_batch(ref, cur, FS, prefilter=False,
                                                           **kw), runs)
    c_f, o_f = cpu_median(lambda: dvv.stretching_batch(ref, cur, FS, **kw), runs)
    print(f"\nstretching: 1 reference, {ntr} currents x {NT} samples, {N_STRETCH} trials")
    print(HEAD)
    print(_row("cemgran stretching_batch, no band-pass", c_raw, c_raw, o_raw["dvv"] - eps,
               o_raw["error"]))
    print(_row("cemgran stretching_batch, zero-phase band-pass", c_f, c_raw, o_f["dvv"] - eps,
               o_f["error"]))
    c_s, s = cpu_median(lambda: seismic_stretching(ref, cur), runs)
    if s is None:
        print("SeisMIC: not installed (pip install '.[peers]')")
    else:
        print(_row("SeisMIC time_stretch_estimate (grid only)", c_s, c_raw, s - eps))
        print(f"speed: SeisMIC / cemgran = {c_s / c_raw:.2f} (no band-pass), "
              f"{c_s / c_f:.2f} (band-pass included)")


def bench_mwcs(ntr: int, subset: int, runs: int) -> None:
    ref, cur, eps = codas_pairs(ntr)
    kw = {"window": WINDOW, "step": STEP, "fmin": BAND[0], "fmax": BAND[1], "tmin": TMIN,
          "tmax": TMAX}
    c_m, o = cpu_median(lambda: dvv.mwcs_batch(ref, cur, FS, **kw), runs)
    print(f"\nMWCS: {ntr} pairs x {NT} samples, {WINDOW:g} µs windows every {STEP:g} µs "
          f"(MSNoise timed on {subset} pairs, scaled)")
    print(HEAD)
    print(_row("cemgran mwcs_batch", c_m, c_m, o["dvv"] - eps, o["error"]))
    n = min(subset, ntr)
    c_n, res = cpu_median(lambda: [msnoise_mwcs(ref[i], cur[i]) for i in range(n)], 1)
    if res[0] is None:
        print("MSNoise: not installed (pip install '.[peers]')")
        return
    v = np.array([r[0] for r in res])
    e = np.array([r[1] for r in res])
    c_n_all = c_n / n * ntr
    print(_row("MSNoise move2obspy.mwcs + dt/t (scaled)", c_n_all, c_m, v - eps[:n], e))
    print(_row(f"cemgran mwcs_batch on the same {n} pairs", c_m / ntr * n, c_m / ntr * n,
               o["dvv"][:n] - eps[:n], o["error"][:n]))
    print(f"speed: MSNoise / cemgran = {c_n_all / c_m:.1f}")


def bench_probes(paths: list[str]) -> None:
    from cemgran.traces import read_probe

    print("\nprobe.h5 pairs, summed traces, common span; dv/v in % (v_cur/v_ref - 1); "
          "band [0.5, 1.5] × the probe frequency, MWCS windows 3 periods of fmin")
    print(f"{'pair':<34}{'cemgran str.':>13}{'± σ':>9}{'SeisMIC':>10}{'':>9}"
          f"{'cemgran MWCS':>14}{'± σ':>9}{'MSNoise':>10}{'± σ':>9}")
    for a, b in zip(paths[:-1], paths[1:]):
        pa, pb = read_probe(a), read_probe(b)
        n = min(len(pa.time_us), len(pb.time_us))
        ra, rb = pa.traces.sum(axis=0)[:n], pb.traces.sum(axis=0)[:n]
        fs, t0 = 1.0 / pa.dt_us, float(pa.time_us[0])
        f = float(pa.attrs.get("frequency_MHz", 1.5))
        band = (0.5 * f, 1.5 * f)
        t_end = t0 + (n - 1) / fs
        tmin = max(t0, 0.0) / (1 - MAX_STRETCH) + 1 / fs
        tmax = (t_end - 2 / fs) / (1 + MAX_STRETCH)
        # SeisMIC stretches about the first sample: pad the records back to lapse time 0
        fa, fb = (dvv.bandpass(x, fs, *band) for x in (ra, rb))
        za, zb = (np.concatenate([np.zeros(max(round(t0 * fs), 0)), x]) for x in (fa, fb))
        name = (f"{os.path.basename(os.path.dirname(os.path.abspath(a)))} -> "
                f"{os.path.basename(os.path.dirname(os.path.abspath(b)))}")
        w = dvv.mwcs_defaults(*band)[0]                 # cemgran's default, for both
        jobs = ((dvv.stretching, (fa, fb, fs), {
                    "tmin": tmin, "tmax": tmax, "fmin": band[0], "fmax": band[1], "t0": t0,
                    "prefilter": False, "allow_low_cc": True, "max_stretch": MAX_STRETCH,
                    "n_stretch": N_STRETCH}),
                (seismic_stretching, (za, zb[None, :], fs, tmin, tmax), {}),
                (dvv.mwcs, (ra, rb, fs, w, w / 2, band[0], band[1]), {"t0": t0}),
                (msnoise_mwcs, (fa, fb, fs, t0, t_end, band, w, w / 2, t0), {}))
        cells = []
        for fn, args, kw in jobs:
            try:
                cells.append(fn(*args, **kw))
            except ValueError as exc:                   # a record too short for the method
                cells.append(exc)
        print(f"{name:<34}" + "".join(_cell(c, w) for c, w in zip(cells, (13, 10, 14, 10))))
        for c in cells:
            if isinstance(c, Exception):
                print(f"    {type(c).__name__}: {c}")


def _cell(c, width: int) -> str:
    """dv/v ± σ in % of a result (cemgran's, SeisMIC's array or MSNoise's pair)."""
    if c is None:
        return f"{'n/a':>{width + 9}}"
    if isinstance(c, Exception):
        return f"{'error':>{width + 9}}"
    if isinstance(c, dvv.DvvResult):
        v, e = c.dvv, c.error
    elif isinstance(c, tuple):
        v, e = c
    else:
        v, e = float(np.ravel(c)[0]), None
    es = "" if e is None else f"{100 * e:.4f}"
    return f"{100 * v:>+{width}.4f}{es:>9}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ntr", type=int, default=1000)
    ap.add_argument("--subset", type=int, default=50, help="pairs timed through MSNoise")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="200 traces, 20 MSNoise pairs, 1 run")
    ap.add_argument("--probes", nargs="+", help="probe.h5 files, compared consecutively")
    a = ap.parse_args()
    if a.quick:
        a.ntr, a.subset, a.runs = 200, 20, 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"dv/v peers benchmark, synthetic codas at {FS} MHz, lapse window {TMIN:g}-{TMAX:g} "
          f"µs, band {BAND[0]}-{BAND[1]} MHz; load average {load:.1f} on {os.cpu_count()} "
          "cores; cpu = median process time")
    bench_stretching(a.ntr, a.runs)
    bench_mwcs(a.ntr, a.subset, a.runs)
    if a.probes:
        bench_probes(a.probes)


if __name__ == "__main__":
    main()
