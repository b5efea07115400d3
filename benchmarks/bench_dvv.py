"""Benchmark of the dv/v batch functions against straightforward per-trace loops.

Targets: stretching over 1000 traces × 4000 samples × 1001 trial stretches <= 5 s; MWCS
over 1000 traces <= 5 s. Each trace has its own reference here; one reference against
many currents (cheaper: the reference is resampled and interpolated once) and the
comparison with SeisMIC and MSNoise are in ``bench_dvv_peers.py``. The straightforward
loops (one trial stretch at a time with ``np.interp`` + ``np.corrcoef``; one window at a
time with numpy FFTs) take minutes on 1000 traces, so they are timed on a subset and
scaled linearly (per-trace cost is constant); the ratio is printed beside. Medians of several runs.

Run: ``.venv/bin/python benchmarks/bench_dvv.py [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import scipy.signal

from cemgran import dvv

FS = 25.0                           # MHz
NT = 4000                           # samples (160 µs)
BAND = (0.75, 2.25)                 # MHz


def synthetic(ntr: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Band-limited noise × decaying envelope; current = reference stretched by eps."""
    rng = np.random.default_rng(seed)
    t = np.arange(NT) / FS
    sos = scipy.signal.butter(4, BAND, "bandpass", fs=FS, output="sos")
    x = scipy.signal.sosfiltfilt(sos, rng.standard_normal((ntr, NT + 400)), axis=1)[:, :NT]
    ref = x * np.exp(-t / 60) * (1 - np.exp(-(t / 2) ** 2))
    eps = rng.uniform(-0.005, 0.005, ntr)           # |δt| <= 0.75 µs at 150 µs
    spl = [scipy.interpolate.make_interp_spline(t, r, k=5) for r in ref]
    cur = np.array([s(np.clip(t * (1 + e), 0, t[-1])) for s, e in zip(spl, eps)])
    return ref, cur, eps


def naive_stretching(ref: np.ndarray, cur: np.ndarray, tmin: float, tmax: float,
                     max_stretch: float, n: int) -> float:
    """Grid search, one trial at a time (the textbook loop), parabola on the best three."""
    t = np.arange(len(ref)) / FS
    w = (t >= tmin) & (t <= tmax)
    eps = np.linspace(-max_stretch, max_stretch, n)
    cc = np.empty(n)
    for k, e in enumerate(eps):
        cc[k] = np.corrcoef(np.interp(t[w] * (1 + e), t, ref), cur[w])[0, 1]
    k = int(np.clip(np.argmax(cc), 1, n - 2))
    y0, y1, y2 = cc[k - 1:k + 2]
    return float(eps[k] + 0.5 * (eps[1] - eps[0]) * (y0 - y2) / (y0 - 2 * y1 + y2))


def naive_mwcs(ref: np.ndarray, cur: np.ndarray, window: float, step: float, tmin: float,
               tmax: float) -> float:
    """One window at a time: detrend, taper, FFT, Hann smoothing, in-band unwrap, WLS."""
    nw = round(window * FS)
    ns = round(step * FS)
    nfft = 4 * nw
    f = np.fft.rfftfreq(nfft, 1 / FS)
    band = (f >= BAND[0]) & (f <= BAND[1])
    tap = scipy.signal.windows.tukey(nw, 0.85)
    k = np.hanning(13)[1:-1]
    k /= k.sum()
    times, dts, ws = [], [], []
    for s in range(round(tmin * FS), round(tmax * FS) - nw + 1, ns):
        a = scipy.signal.detrend(ref[s:s + nw]) * tap
        b = scipy.signal.detrend(cur[s:s + nw]) * tap
        Fa, Fb = np.fft.rfft(a, nfft), np.fft.rfft(b, nfft)
        X = Fa * np.conj(Fb)
        Xs = np.convolve(X.real, k, "same") + 1j * np.convolve(X.imag, k, "same")
        Pa = np.convolve(np.abs(Fa) ** 2, k, "same")
        Pb = np.convolve(np.abs(Fb) ** 2, k, "same")
        c = np.clip(np.abs(Xs[band]) / np.sqrt(Pa[band] * Pb[band]), 0, 0.99)
        w = c ** 2 / (1 - c ** 2)
        om = 2 * np.pi * f[band]
        phi = np.unwrap(np.angle(Xs[band]))
        m = (w * om * phi).sum() / (w * om * om).sum()
        r = phi - m * om
        e = np.sqrt((w * r * r).sum() / ((len(om) - 1) * (w * om * om).sum()))
        times.append((s + (nw - 1) / 2) / FS)
        dts.append(m)
        ws.append(1 / max(e, 1e-12) ** 2)
    T, D, W = map(np.asarray, (times, dts, ws))
    return float(-(W * T * D).sum() / (W * T * T).sum())


CPU: list[float] = []


def median_time(fn, runs: int) -> tuple[float, object]:
    """Median wall time of ``runs`` calls; the median CPU time goes to ``CPU[-1]``."""
    ts, cs, out = [], [], None
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    CPU.append(statistics.median(cs))
    return statistics.median(ts), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ntr", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--subset", type=int, default=5, help="traces timed in the naive loops")
    ap.add_argument("--quick", action="store_true", help="200 traces, 1 run")
    a = ap.parse_args()
    if a.quick:
        a.ntr, a.runs, a.subset = 200, 1, 2
    ref, cur, eps = synthetic(a.ntr)
    tmin, tmax, smax, nst = 5.0, 150.0, 0.05, 1001
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"dv/v benchmark: {a.ntr} traces x {NT} samples at {FS} MHz, "
          f"median of {a.runs} run(s); load average {load:.1f} on {os.cpu_count()} cores")

    t_s, out = median_time(lambda: dvv.stretching_batch(
        ref, cur, FS, tmin=tmin, tmax=tmax, max_stretch=smax, n_stretch=nst,
        fmin=BAND[0], fmax=BAND[1]), a.runs)
    err_s = float(np.max(np.abs(out["dvv"] - eps)))
    sub = slice(0, a.subset)
    t_n, naive = median_time(lambda: [naive_stretching(r, c, tmin, tmax, smax, nst)
                                      for r, c in zip(ref[sub], cur[sub])], max(1, a.runs - 1))
    t_n_all = t_n / a.subset * a.ntr
    err_n = float(np.max(np.abs(np.asarray(naive) - eps[sub])))

    kw = {"window": 4.0, "step": 1.0, "fmin": BAND[0], "fmax": BAND[1], "tmin": tmin,
          "tmax": tmax}
    t_m, outm = median_time(lambda: dvv.mwcs_batch(ref, cur, FS, **kw), a.runs)
    err_m = float(np.nanmax(np.abs(outm["dvv"] - eps)))
    nsub = min(a.ntr, 10 * a.subset)
    t_l, _ = median_time(lambda: [dvv.mwcs_batch(ref[i], cur[i], FS, **kw)
                                  for i in range(nsub)], 1)
    t_l_all = t_l / nsub * a.ntr
    t_nm, naivem = median_time(lambda: [naive_mwcs(ref[i], cur[i], 4.0, 1.0, tmin, tmax)
                                        for i in range(nsub)], 1)
    t_nm_all = t_nm / nsub * a.ntr
    err_nm = float(np.max(np.abs(np.asarray(naivem) - eps[:nsub])))

    n_win = len(outm["times"])
    c_s, c_n, c_m, c_l, c_nm = CPU
    sc = a.ntr / a.subset
    scm = a.ntr / nsub
    rows = [
        ("stretching_batch (1001 trials)", t_s, c_s, 1.0, err_s),
        ("per-trace interp+corrcoef loop (scaled)", t_n_all, c_n * sc, t_n_all / t_s, err_n),
        (f"mwcs_batch ({n_win} windows/trace)", t_m, c_m, 1.0, err_m),
        ("mwcs_batch called per trace (scaled)", t_l_all, c_l * scm, t_l_all / t_m, None),
        ("per-window numpy loop, naive (scaled)", t_nm_all, c_nm * scm, t_nm_all / t_m, err_nm),
    ]
    print(f"{'method':<44}{'wall (s)':>10}{'cpu (s)':>10}{'ratio':>8}{'max |err|':>12}")
    for name, w, c, r, e in rows:
        es = f"{e:12.1e}" if e is not None else " " * 12
        print(f"{name:<44}{w:>10.2f}{c:>10.2f}{r:>8.1f}{es}")
    ok = (t_s <= 5.0 or a.ntr < 1000, t_m <= 5.0 or a.ntr < 1000)
    print(f"targets (1000 traces <= 5 s wall): stretching {'met' if ok[0] else 'MISSED'}, "
          f"mwcs {'met' if ok[1] else 'MISSED'} (wall time depends on the load; cpu is the "
          "process time, all threads)")


if __name__ == "__main__":
    main()
