"""Verification of cemgran.dvv on synthetic codas with known velocity changes.

Synthetic coda: a seeded sum of sinusoids with random frequencies (Gaussian spectrum
centred at 1.5 MHz) times a smooth onset and an exponential decay, evaluated
analytically, so ``s(t(1+eps))`` is exact — no interpolation error in the truth.
Units: µs and MHz, 25 MHz sampling.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import scipy.interpolate
from obspy import Trace, UTCDateTime
from obspy.signal.regression import linear_regression

from cemgran import dvv

FS = 25.0                      # MHz
FC = 1.5                       # MHz
BAND = (0.75, 2.25)            # MHz


def modes(n: int, k: int, seed: int, sigma_f: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(FC, sigma_f, (n, k)), rng.uniform(0, 2 * np.pi, (n, k))


def coda(t: np.ndarray, f: np.ndarray, ph: np.ndarray, eps=0.0, shift=0.0, tau: float = 15.0,
         onset: float = 2.0, decay: bool = True) -> np.ndarray:
    """Rows s((t - shift)(1 + eps)) for each realisation (f, ph rows)."""
    eps = np.broadcast_to(np.asarray(eps, float), (f.shape[0],))
    ts = (t[None, :] - shift) * (1 + eps[:, None])
    env = np.ones_like(ts)
    if decay:
        env = (1 - np.exp(-(np.maximum(ts, 0) / onset) ** 2)) * np.exp(-ts / tau)
    out = np.empty_like(ts)
    for i in range(f.shape[0]):
        out[i] = np.cos(2 * np.pi * f[i][:, None] * ts[i][None, :] + ph[i][:, None]).sum(0)
    return out * env * math.sqrt(2.0 / f.shape[1])


def gaussian_noise(rng: np.random.Generator, n: int, nt: int, T: float) -> np.ndarray:
    """Unit-variance noise with power spectrum exp(-π² T² (f - fc)²) (Weaver's model)."""
    nf = 2 * nt
    F = np.fft.rfft(rng.standard_normal((n, nf)), axis=1)
    f = np.fft.rfftfreq(nf, 1 / FS)
    F *= np.exp(-np.pi ** 2 * T ** 2 * (f - FC) ** 2 / 2)
    x = np.fft.irfft(F, nf, axis=1)[:, :nt]
    return x / x.std(axis=1, keepdims=True)


T50 = np.arange(0, 50, 1 / FS)
EPS = np.array([-5e-3, -1e-3, 2e-4, 1e-3, 5e-3])


@pytest.fixture(scope="module")
def clean_pairs():
    f, ph = modes(len(EPS), 200, seed=11)
    return coda(T50, f, ph, 0.0), coda(T50, f, ph, EPS)


# ----------------------------------------------------------------------------- noise free


def test_stretching_recovers_known_stretch_noise_free(clean_pairs):
    ref, cur = clean_pairs
    out = dvv.stretching_batch(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.02, n_stretch=401)
    np.testing.assert_allclose(out["dvv"], EPS, rtol=0, atol=1e-5)
    assert np.all(out["cc"] > 0.9999)
    assert not out["at_bound"].any()
    # the single-pair API gives the same numbers
    r = dvv.stretching(ref[0], cur[0], FS, tmin=2, tmax=40, max_stretch=0.02, n_stretch=401)
    assert r.dvv == pytest.approx(out["dvv"][0], abs=1e-12)
    assert r.method == "stretching" and r.cc == pytest.approx(out["cc"][0])


def test_mwcs_recovers_known_stretch_noise_free(clean_pairs):
    ref, cur = clean_pairs
    out = dvv.mwcs_batch(ref, cur, FS, window=4, step=1, fmin=BAND[0], fmax=BAND[1],
                         tmin=2, tmax=40)
    np.testing.assert_allclose(out["dvv"], EPS, rtol=0, atol=5e-5)
    assert np.all(out["n_used"] == len(out["times"]))


def test_batch_of_one_reference_broadcasts(clean_pairs):
    ref, cur = clean_pairs
    a = dvv.stretching_batch(ref[0], cur[[0]], FS, tmin=2, tmax=40, max_stretch=0.02,
                             n_stretch=201)
    b = dvv.stretching_batch(ref[[0]], cur[[0]], FS, tmin=2, tmax=40, max_stretch=0.02,
                             n_stretch=201)
    assert a["dvv"][0] == pytest.approx(b["dvv"][0], abs=1e-14)


def test_stretching_is_about_the_origin_not_the_first_sample():
    # a record that starts 3 µs after the excitation: the stretch is still about t = 0
    t0 = 3.0
    t = t0 + np.arange(0, 40, 1 / FS)
    f, ph = modes(1, 200, seed=3)
    ref, cur = coda(t, f, ph, 0.0), coda(t, f, ph, 4e-3)
    out = dvv.stretching_batch(ref, cur, FS, tmin=5, tmax=38, max_stretch=0.02, n_stretch=201,
                               t0=t0)
    assert out["dvv"][0] == pytest.approx(4e-3, abs=1e-5)
    m = dvv.mwcs_batch(ref, cur, FS, window=4, step=1, fmin=0.75, fmax=2.25, tmin=5, tmax=40,
                       t0=t0)
    assert m["dvv"][0] == pytest.approx(4e-3, abs=5e-5)
    # ignoring t0 (stretching about the first sample) would be badly wrong
    wrong = dvv.stretching_batch(ref, cur, FS, tmin=2, tmax=35, max_stretch=0.02,
                                 n_stretch=201, t0=0.0)
    assert abs(wrong["dvv"][0] - 4e-3) > 3e-4


# ----------------------------------------------------------------------------- noisy: Weaver


@pytest.mark.parametrize("noise", [0.1, 0.3, 0.6])
def test_stretching_error_matches_weaver_bound(noise):
    """≥100 noisy realisations: rms error within 1.5× Weaver, reported error ≈ spread."""
    n, k, eps = 120, 100, 2e-3
    t = np.arange(0, 32, 1 / FS)
    B = BAND[1] - BAND[0]
    T = 1.0 / B
    # Weaver's model: stationary coda with a Gaussian spectrum exp(-π²T²(f-fc)²)
    f, ph = modes(n, k, seed=100 + int(noise * 10), sigma_f=1 / (math.sqrt(2) * math.pi * T))
    rng = np.random.default_rng(7 + int(noise * 10))
    ref = coda(t, f, ph, 0.0, decay=False) + noise * gaussian_noise(rng, n, len(t), T)
    cur = coda(t, f, ph, eps, decay=False) + noise * gaussian_noise(rng, n, len(t), T)
    out = dvv.stretching_batch(ref, cur, FS, tmin=5, tmax=30, max_stretch=0.02,
                               n_stretch=201, fmin=BAND[0], fmax=BAND[1])
    err = out["dvv"] - eps
    rms = float(np.sqrt(np.mean(err ** 2)))
    bound = float(dvv.weaver_error(np.mean(out["cc"]), 5, 30, FC, B))
    assert 1 / 1.5 < rms / bound < 1.5
    reported = float(np.sqrt(np.mean(out["error"] ** 2)))
    assert 1 / 1.5 < reported / np.std(err) < 1.5
    # without a band the error uses the spectral centroid/width: same calibration
    out2 = dvv.stretching_batch(ref, cur, FS, tmin=5, tmax=30, max_stretch=0.02, n_stretch=201)
    assert np.mean(out2["bandwidth"]) == pytest.approx(B, rel=0.1)
    assert 1 / 1.5 < np.sqrt(np.mean(out2["error"] ** 2)) / np.std(err) < 1.5


def test_mwcs_error_is_calibrated_on_noisy_codas():
    n, eps, noise = 100, 2e-3, 0.2
    t = np.arange(0, 32, 1 / FS)
    f, ph = modes(n, 100, seed=42, sigma_f=1 / (math.sqrt(2) * math.pi / 1.5))
    rng = np.random.default_rng(43)
    ref = coda(t, f, ph, 0.0, decay=False) + noise * gaussian_noise(rng, n, len(t), 1 / 1.5)
    cur = coda(t, f, ph, eps, decay=False) + noise * gaussian_noise(rng, n, len(t), 1 / 1.5)
    out = dvv.mwcs_batch(ref, cur, FS, window=4, step=1, fmin=BAND[0], fmax=BAND[1],
                         tmin=5, tmax=30)
    err = out["dvv"] - eps
    assert abs(np.mean(err)) < 3 * np.std(err) / math.sqrt(n)          # unbiased
    assert 0.5 < np.sqrt(np.mean(out["error"] ** 2)) / np.std(err) < 2.0


# ----------------------------------------------------------------------------- MWCS shapes


def test_mwcs_recovers_a_constant_delay():
    f, ph = modes(1, 200, seed=5)
    d = 0.07                                   # µs
    ref, cur = coda(T50, f, ph), coda(T50, f, ph, shift=d)
    out = dvv.mwcs_batch(ref, cur, FS, window=4, step=1, fmin=0.75, fmax=2.25, tmin=3,
                         tmax=45, intercept=True)
    good = out["window_coherence"][0] > 0.95
    assert good.sum() > 30
    np.testing.assert_allclose(out["dt"][0][good], d, atol=5e-4)           # 0.7 %
    assert out["intercept"][0] == pytest.approx(d, abs=1e-4)
    assert out["dt_over_t"][0] == pytest.approx(0.0, abs=5e-6)


def test_mwcs_recovers_a_linear_delay():
    # δt(t) = b + a t: a clock offset b plus a stretch
    f, ph = modes(1, 200, seed=6)
    b, eps = 0.05, 3e-3
    ref, cur = coda(T50, f, ph), coda(T50, f, ph, eps=eps, shift=b)
    out = dvv.mwcs_batch(ref, cur, FS, window=4, step=1, fmin=0.75, fmax=2.25, tmin=3,
                         tmax=45, intercept=True)
    # cur(t) = s((t-b)(1+eps)): a feature at t_r arrives at t_r/(1+eps) + b
    assert out["intercept"][0] == pytest.approx(b, abs=5e-4)
    assert out["dvv"][0] == pytest.approx(eps, abs=5e-5)
    lapse = out["lapse"][0]
    pred = b - eps * lapse / (1 + eps / 2)     # midpoint convention
    np.testing.assert_allclose(out["dt"][0], pred, atol=5e-3)


@pytest.mark.parametrize("eps", [1e-2, -1e-2])
def test_no_cycle_slips_at_one_percent(eps):
    # δt reaches 0.4 µs at 40 µs: more than half a period at fmax, 1/5 of a period at fc
    f, ph = modes(1, 200, seed=8)
    rng = np.random.default_rng(9)
    ref = coda(T50, f, ph) + 0.02 * rng.standard_normal(len(T50))
    cur = coda(T50, f, ph, eps) + 0.02 * rng.standard_normal(len(T50))
    out = dvv.mwcs_batch(ref, cur, FS, window=4, step=1, fmin=0.75, fmax=2.25, tmin=2,
                         tmax=45, min_coherence=0.0)
    truth = -eps * out["lapse"][0] / (1 + eps / 2)
    # no window is off by a cycle (1/fc = 0.67 µs): all within a tenth of a period
    assert np.max(np.abs(out["dt"][0] - truth)) < 0.1 / FC
    assert out["dvv"][0] == pytest.approx(eps, abs=2e-4)
    s = dvv.stretching_batch(ref, cur, FS, tmin=2, tmax=45, max_stretch=0.05, n_stretch=1001)
    assert s["dvv"][0] == pytest.approx(eps, abs=2e-5)


@pytest.mark.parametrize("eps", [3e-2, -3e-2])
def test_mwcs_tracks_cycles_for_large_changes(eps):
    """δt up to 1.2 µs (two periods at fmax): the global maximum jumps cycles, tracking
    the running fit from the early windows does not."""
    f, ph = modes(1, 200, seed=10)
    ref, cur = coda(T50, f, ph), coda(T50, f, ph, eps)
    kw = {"tmin": 2, "tmax": 40, "max_dt": 2.0, "min_coherence": 0.0}
    out = dvv.mwcs_batch(ref, cur, FS, 4, 1, 0.75, 2.25, **kw)
    truth = -eps * out["lapse"][0] / (1 + eps / 2)
    assert np.max(np.abs(out["dt"][0] - truth)) < 0.1 / FC
    assert out["dvv"][0] == pytest.approx(eps, abs=2e-4)
    loose = dvv.mwcs_batch(ref, cur, FS, 4, 1, 0.75, 2.25, track=False, **kw)
    assert np.max(np.abs(loose["dt"][0] - truth)) > 0.5 / FC


# ----------------------------------------------------------------------------- signs


@pytest.mark.parametrize("eps", [4e-3, -4e-3])
def test_sign_convention_both_ways(eps):
    """Current faster (compressed in time) → dvv > 0 and δt < 0; slower → the opposite."""
    f, ph = modes(1, 200, seed=12)
    ref, cur = coda(T50, f, ph)[0], coda(T50, f, ph, eps)[0]
    s = dvv.stretching(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.02, n_stretch=201)
    m = dvv.mwcs(ref, cur, FS, window=4, step=1, fmin=0.75, fmax=2.25, tmin=2, tmax=40)
    assert np.sign(s.dvv) == np.sign(eps) == np.sign(m.dvv)
    assert np.all(np.sign(m.details["dt"]) == -np.sign(eps))
    # swapping reference and current flips the sign (and the value, to first order)
    s2 = dvv.stretching(cur, ref, FS, tmin=2, tmax=40, max_stretch=0.02, n_stretch=201)
    m2 = dvv.mwcs(cur, ref, FS, window=4, step=1, fmin=0.75, fmax=2.25, tmin=2, tmax=40)
    assert s2.dvv == pytest.approx(1 / (1 + eps) - 1, abs=1e-5)
    assert m2.dvv == pytest.approx(1 / (1 + eps) - 1, abs=5e-5)
    # the same on obspy traces (seconds and Hz), with µs parameters
    tr_r = Trace(ref, header={"sampling_rate": FS * 1e6, "starttime": UTCDateTime(0)})
    tr_c = Trace(cur, header={"sampling_rate": FS * 1e6, "starttime": UTCDateTime(0)})
    r = dvv.measure_pair(tr_r, tr_c, "mwcs", units="us", window=4, step=1, fmin=0.75,
                         fmax=2.25, tmin=2, tmax=40)
    assert r.dvv == pytest.approx(m.dvv, abs=1e-12)
    r2 = dvv.measure_pair(tr_r, tr_c, "stretching", units="s", tmin=2e-6, tmax=40e-6,
                          max_stretch=0.02, n_stretch=201)
    assert r2.dvv == pytest.approx(s.dvv, abs=1e-9)
    assert r2.params["units"] == {"time": "s", "frequency": "Hz"}
    # MWCS window and step from the band (3 periods of fmin, half-window steps), in
    # either unit system
    d_us = dvv.measure_pair(tr_r, tr_c, "mwcs", units="us", tmin=2, tmax=40, fmin=0.75,
                            fmax=2.25)
    d_s = dvv.measure_pair(tr_r, tr_c, "mwcs", units="s", tmin=2e-6, tmax=40e-6,
                           fmin=0.75e6, fmax=2.25e6)
    assert d_us.params["window"] == pytest.approx(4.0) and d_us.params["step"] == 2.0
    assert d_s.params["window"] == pytest.approx(4e-6)
    assert d_s.dvv == pytest.approx(d_us.dvv, abs=1e-9)


# ----------------------------------------------------------------------------- reference bugs


def _naive_dc_unwrap_delay(ref, cur, fs, fmin, fmax):
    """MSNoise-style delay of one window: phase unwrapped from DC, fit through origin."""
    n = len(ref)
    tap = np.hanning(n)
    nfft = 4 * n
    X = np.fft.rfft(ref * tap, nfft) * np.conj(np.fft.rfft(cur * tap, nfft))
    k = np.ones(11) / 11
    X = np.convolve(X.real, k, "same") + 1j * np.convolve(X.imag, k, "same")
    f = np.fft.rfftfreq(nfft, 1 / fs)
    phi = np.angle(X)
    phi[0] = 0.0
    phi = np.unwrap(phi)
    b = (f >= fmin) & (f <= fmax)
    w = 2 * np.pi * f[b]
    return float((w * phi[b]).sum() / (w * w).sum())


def test_bug_unwrapping_from_dc_cycle_slips():
    """Incoherent energy below fmin must not leak cycle slips into the band."""
    f, ph = modes(1, 200, seed=21)
    rng = np.random.default_rng(22)
    eps = 5e-3
    lo = np.linspace(0.05, 0.5, 40)

    def low_noise():
        p = rng.uniform(0, 2 * np.pi, lo.size)
        return 2.0 * np.cos(2 * np.pi * lo[:, None] * T50[None, :] + p[:, None]).sum(0) / 6

    ref = coda(T50, f, ph)[0] + low_noise()
    cur = coda(T50, f, ph, eps)[0] + low_noise()
    out = dvv.mwcs_batch(ref, cur, FS, window=4, step=1, fmin=0.75, fmax=2.25, tmin=2,
                         tmax=40, min_coherence=0.0)
    truth = -eps * out["lapse"][0] / (1 + eps / 2)
    assert np.max(np.abs(out["dt"][0] - truth)) < 0.02
    assert out["dvv"][0] == pytest.approx(eps, abs=1e-4)
    # the DC-unwrapping estimator slips on the same windows (the test can tell)
    nw = 100
    naive = np.array([_naive_dc_unwrap_delay(ref[s:s + nw], cur[s:s + nw], FS, 0.75, 2.25)
                      for s in range(50, 900, 25)])
    centres = (np.arange(50, 900, 25) + (nw - 1) / 2) / FS
    assert np.max(np.abs(naive - (-eps * centres))) > 0.2


def test_bug_weights_are_consistent():
    """Slope and error from the same 1/σ² weights: invariant to the weights' scale and
    equal to the Monte-Carlo spread (MSNoise mixed 1/σ and 1/σ²)."""
    rng = np.random.default_rng(3)
    x = np.linspace(1, 10, 40)
    sig = 0.05 + 0.3 * rng.random(40)
    y = 0.2 * x + sig * rng.standard_normal((4000, 40))
    res = dvv.dt_regression(x, y, sig)
    assert np.std(res["slope"]) == pytest.approx(1 / np.sqrt(np.sum(x ** 2 / sig ** 2)),
                                                 rel=0.05)
    # error = propagated (inflated only when the scatter exceeds it): the mean matches
    assert np.median(res["slope_error"]) == pytest.approx(np.std(res["slope"]), rel=0.1)
    res2 = dvv.dt_regression(x, y, 7.0 * sig)           # rescaled σ: same slope
    np.testing.assert_allclose(res2["slope"], res["slope"], rtol=1e-12)
    # the MSNoise mixture sqrt(e Σ v²w² / (Σ w v²)²) with w = 1/σ is not the spread
    w = 1 / sig
    m = (w ** 2 * x * y).sum(1) / (w ** 2 * x * x).sum()
    e = ((y - m[:, None] * x) ** 2).sum(1) / 39
    mixed = np.sqrt(e * (x ** 2 * w ** 2).sum() / ((w * x ** 2).sum()) ** 2)
    assert abs(np.median(mixed) / np.std(m) - 1) > 0.3
    # MWCS: scaling the traces (hence spectra) leaves δt and its error unchanged
    f, ph = modes(1, 150, seed=2)
    ref = coda(T50, f, ph) + 0.05 * rng.standard_normal(len(T50))
    cur = coda(T50, f, ph, 2e-3) + 0.05 * rng.standard_normal(len(T50))
    a = dvv.mwcs_batch(ref, cur, FS, 4, 1, 0.75, 2.25, tmin=2, tmax=40)
    b = dvv.mwcs_batch(1e3 * ref, 1e-2 * cur, FS, 4, 1, 0.75, 2.25, tmin=2, tmax=40)
    np.testing.assert_allclose(b["dt"], a["dt"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b["dt_error"], a["dt_error"], rtol=1e-9)


def test_bug_time_axis_with_non_integer_step():
    """step·fs = 12.5: centres follow the actual windows (no drift) and dt/t is right."""
    f, ph = modes(1, 200, seed=31)
    eps = 3e-3
    ref, cur = coda(T50, f, ph), coda(T50, f, ph, eps)
    out = dvv.mwcs_batch(ref, cur, FS, window=4, step=0.5, fmin=0.75, fmax=2.25, tmin=2,
                         tmax=45, time_reference="centre")
    k = np.arange(len(out["times"]))
    assert np.max(np.abs(out["times"] - (2 + (100 - 1) / 2 / FS + 0.5 * k))) <= 0.5 / FS + 1e-12
    # the centres of the windows actually used: starts on the sample grid
    starts = out["times"] * FS - (100 - 1) / 2 - 2 * FS
    np.testing.assert_allclose(starts, np.round(starts), atol=1e-9)
    assert out["dvv"][0] == pytest.approx(eps, abs=5e-5)
    out_e = dvv.mwcs_batch(ref, cur, FS, window=4, step=0.5, fmin=0.75, fmax=2.25, tmin=2,
                           tmax=45)
    assert out_e["dvv"][0] == pytest.approx(eps, abs=2e-5)


def test_bug_errors_in_time_units_not_samples():
    """The same signals sampled at 20 and 40 MHz give the same δt and error in µs."""
    f, ph = modes(1, 200, seed=41)
    fn, pn = modes(2, 200, seed=42)
    eps = 2e-3
    res = {}
    for fs in (20.0, 40.0):
        t = np.arange(0, 40, 1 / fs)
        ref = coda(t, f, ph)[0] + 0.1 * coda(t, fn[:1], pn[:1])[0]
        cur = coda(t, f, ph, eps)[0] + 0.1 * coda(t, fn[1:], pn[1:])[0]
        res[fs] = dvv.mwcs_batch(ref, cur, fs, window=4, step=1, fmin=0.75, fmax=2.25,
                                 tmin=2, tmax=38)
    a, b = res[20.0], res[40.0]
    np.testing.assert_allclose(a["times"], b["times"], atol=0.05)
    np.testing.assert_allclose(a["dt"], b["dt"], atol=5e-3)
    ratio = np.median(b["dt_error"] / a["dt_error"])
    assert 0.7 < ratio < 1.4                         # index units would give 2 (or 1/2)
    assert b["dvv"][0] == pytest.approx(a["dvv"][0], abs=2e-4)


def test_bug_regression_error_not_zero_on_noise_free_data():
    """obspy's linear_regression scales by the residuals: zero on an exact line."""
    t = np.linspace(2, 40, 30)
    sig = np.full(30, 1e-3)
    dt = -2e-3 * t
    _, e_obspy = linear_regression(t, dt, 1 / sig)
    assert e_obspy < 1e-12
    res = dvv.dt_regression(t, dt, sig)
    assert res["slope"] == pytest.approx(-2e-3, rel=1e-12)
    assert res["slope_error"] == pytest.approx(1 / np.sqrt(np.sum(t ** 2 / sig ** 2)), rel=1e-9)
    # and it is inflated, not shrunk, when the scatter exceeds the stated errors
    rng = np.random.default_rng(0)
    noisy = dt + 5e-3 * rng.standard_normal(30)
    r2 = dvv.dt_regression(t, noisy, sig)
    assert r2["slope_error"] > 3 * res["slope_error"]


def test_stretching_flags_the_search_bound():
    f, ph = modes(1, 150, seed=51)
    ref, cur = coda(T50, f, ph)[0], coda(T50, f, ph, 0.03)[0]
    # a change beyond the search range correlates badly: an error by default
    with pytest.raises(ValueError, match=r"cc = 0\.\d+ .*on the search bound.*min_cc = 0\.5"):
        dvv.stretching(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.01, n_stretch=101)
    with pytest.warns(RuntimeWarning, match="bound"):
        r = dvv.stretching(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.01, n_stretch=101,
                           allow_low_cc=True)
    assert r.details["at_bound"] and r.at_bound and r.cc < dvv.LOW_CC
    assert r.dvv == pytest.approx(0.01)
    # the JSON says so without --details, and so it does when the optimum is inside
    assert r.to_dict(details=False)["at_bound"] is True
    inside = dvv.stretching(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.05, n_stretch=101)
    assert inside.to_dict(details=False)["at_bound"] is False
    tr_r = Trace(ref, header={"sampling_rate": FS * 1e6})
    tr_c = Trace(cur, header={"sampling_rate": FS * 1e6})
    with pytest.raises(ValueError, match="search bound"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        dvv.measure_pair(tr_r, tr_c, "stretching", units="us", tmin=2, tmax=40,
                         max_stretch=0.01, n_stretch=101, allow_low_cc=True)


# ----------------------------------------------------------------------------- bad input


def test_bad_input_is_rejected_with_a_named_error():
    f, ph = modes(1, 100, seed=61)
    ref, cur = coda(T50, f, ph)[0], coda(T50, f, ph, 1e-3)[0]
    with pytest.raises(ValueError, match="different lengths"):
        dvv.stretching(ref, cur[:-3], FS)
    bad = cur.copy()
    bad[100] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        dvv.mwcs(ref, bad, FS, 4, 1, 0.75, 2.25)
    with pytest.raises(ValueError, match="empty window"):
        dvv.stretching(ref, cur, FS, tmin=10.0, tmax=10.1)
    with pytest.raises(ValueError, match="tmin"):
        dvv.mwcs(ref, cur, FS, 4, 1, 0.75, 2.25, tmin=20, tmax=10)
    with pytest.raises(ValueError, match="Nyquist"):
        dvv.mwcs(ref, cur, FS, 4, 1, 0.75, 20.0)
    with pytest.raises(ValueError, match="Nyquist"):
        dvv.stretching(ref, cur, FS, fmin=1, fmax=13)
    with pytest.raises(ValueError, match="fmin"):
        dvv.mwcs(ref, cur, FS, 4, 1, 2.0, 1.0)
    with pytest.raises(ValueError, match="tmax"):
        dvv.stretching(ref, cur, FS, tmin=2, tmax=49.9, max_stretch=0.05)
    with pytest.raises(ValueError, match="window"):
        dvv.mwcs(ref, cur, FS, window=0.1, step=1, fmin=0.75, fmax=2.25)
    with pytest.raises(ValueError, match="min_coherence"):
        dvv.mwcs(ref, 0.0 * cur + np.random.default_rng(0).standard_normal(len(cur)), FS,
                 4, 1, 0.75, 2.25, tmin=2, tmax=40, min_coherence=0.99)
    tr_r = Trace(ref, header={"sampling_rate": 25e6})
    tr_c = Trace(cur, header={"sampling_rate": 20e6})
    with pytest.raises(ValueError, match="sampling rates"):
        dvv.measure_pair(tr_r, tr_c, "stretching")
    tr_c = Trace(cur[:-1], header={"sampling_rate": 25e6})
    with pytest.raises(ValueError, match="different spans.*trim=True"):
        dvv.measure_pair(tr_r, tr_c, "mwcs", window=4e-6, step=1e-6, fmin=0.75e6, fmax=2.25e6,
                         trim=False)
    tr_c = Trace(cur, header={"sampling_rate": 25e6, "starttime": UTCDateTime(0) + 0.3e-7})
    with pytest.raises(ValueError, match="not on one time grid"):
        dvv.measure_pair(tr_r, tr_c, "stretching")
    with pytest.raises(ValueError, match="method"):
        dvv.measure_pair(tr_r, tr_r, "wavelet")


def test_result_to_dict_is_json_ready():
    f, ph = modes(1, 100, seed=71)
    ref, cur = coda(T50, f, ph)[0], coda(T50, f, ph, 1e-3)[0]
    m = dvv.mwcs(ref, cur, FS, 4, 1, 0.75, 2.25, tmin=2, tmax=40)
    d = json.loads(json.dumps(m.to_dict()))
    assert {"dvv", "error", "coherence", "method", "params"} <= set(d)
    assert d["params"]["window"] == 4 and d["params"]["fmin"] == 0.75
    assert len(d["details"]["dt"]) == len(d["details"]["times"])
    s = dvv.stretching(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.01, n_stretch=101)
    d = json.loads(json.dumps(s.to_dict(details=False)))
    assert set(d) == {"dvv", "error", "cc", "method", "params", "definition",
                      "definition_formula", "at_bound"}
    assert d["definition"] == "ratio" and d["at_bound"] is False
    assert d["params"]["max_stretch"] == 0.01


# ----------------------------------------------------------------------------- time of flight


def _pulse(t, t_peak, f=1.5, sign=1.0):
    """A Gaussian-windowed cosine whose largest peak is at t_peak (side lobes < 0.4)."""
    return sign * np.exp(-((t - t_peak) * f * 2) ** 2) * np.cos(2 * np.pi * f * (t - t_peak))


def test_time_of_flight_sub_sample():
    t = np.arange(0, 20, 0.04)
    src = _pulse(t, 0.5)
    rec = 0.3 * _pulse(t, 4.2345, sign=-1.0) + 0.05 * _pulse(t, 2.0)   # small precursor
    tof = dvv.time_of_flight(rec, t, src)
    assert tof == pytest.approx(4.2345 - 0.5, abs=2e-3)
    assert dvv.time_of_flight(rec, t) == pytest.approx(4.2345, abs=2e-3)
    # a lower threshold picks the precursor
    assert dvv.time_of_flight(rec, t, threshold=0.1) == pytest.approx(2.0, abs=2e-3)
    assert dvv.velocity(10.0, tof) == pytest.approx(10.0 / (4.2345 - 0.5), rel=1e-3)
    with pytest.raises(ValueError, match="zero"):
        dvv.time_of_flight(0 * rec, t)


def test_tof_statistics_over_receivers():
    t = np.arange(0, 20, 0.04)
    delays = 4.0 + np.linspace(-0.1, 0.1, 11)
    X = np.array([_pulse(t, d) for d in delays])
    X = np.vstack([X, np.zeros((3, len(t)))])         # receivers on no bead
    s = dvv.tof_statistics(X, t, _pulse(t, 0.5))
    assert s["n"] == 11
    assert s["mean"] == pytest.approx(3.5, abs=2e-3)
    assert s["std"] == pytest.approx(np.std(delays, ddof=1), rel=0.02)
    assert np.isnan(s["tof"][-1])


def test_guided_tof_statistics_ignore_a_strong_coda_on_some_receivers():
    t = np.arange(0, 20, 0.04)
    delays = 4.0 + np.linspace(-0.1, 0.1, 20)
    X = np.array([_pulse(t, d) for d in delays])
    X[::4] = 0.4 * X[::4] + _pulse(t, 9.0)          # 5 receivers: coda twice the arrival
    free = dvv.tof_statistics(X, t)
    assert free["mean"] > 5.0                        # unguided: picked on the coda
    assert free["median"] == pytest.approx(4.0, abs=0.1)
    g = dvv.tof_statistics(X, t, guide_us=4.0, search_us=1 / 3)
    assert g["mean"] == pytest.approx(4.0, abs=2e-3)
    np.testing.assert_allclose(g["tof"], delays, atol=3e-3)
    with pytest.raises(ValueError, match="search_us"):
        dvv.tof_statistics(X, t, guide_us=4.0)
    with pytest.raises(ValueError, match="samples"):
        dvv.tof_statistics(X, t, guide_us=40.0, search_us=0.1)


# ----------------------------------------------------------------------------- doublet series


def test_doublet_series_decomposition():
    """States with known thickness and velocity: δl exact, δv accumulated within 1e-4."""
    strains = np.array([0.0, 0.002, 0.005, 0.008])
    dv_true = np.array([0.0, 0.004, -0.006, -0.012])  # V_i/V_0 - 1
    l0 = 10.0
    th = l0 * (1 - strains)
    t = np.arange(0, 50, 1 / FS)
    f, ph = modes(3, 150, seed=81)
    states = {}
    for i, name in enumerate(["initial", "e0.002", "e0.005", "e0.008"]):
        # travel times scale by (l_i/l_0)/(V_i/V_0): cur(t) = ref(t (V/V0)/(l/l0))
        s = (1 + dv_true[i]) / (th[i] / l0) - 1
        states[name] = coda(t, f, ph, s)                # 3 receivers
    rows = dvv.doublet_series(states, strains, l0, t, method="mwcs", window=4, step=1,
                              fmin=0.75, fmax=2.25, tmin=2, tmax=40)
    assert [r["state"] for r in rows] == list(states)
    for i, r in enumerate(rows):
        assert r["dl"] == pytest.approx(th[i] / l0 - 1, abs=1e-15)
        assert r["dv"] == pytest.approx(dv_true[i], abs=1e-4 * max(i, 1))
        assert r["dv_linear"] == pytest.approx(r["dl"] - r["dt"], abs=2e-3)
    errs = [r["error"] for r in rows]
    assert errs[0] == 0 and np.all(np.diff(errs) >= 0)
    # stretching gives the same decomposition
    rows_s = dvv.doublet_series(list(states.values()), strains, list(th), t,
                                method="stretching", tmin=2, tmax=40, max_stretch=0.05,
                                n_stretch=201)
    for r, rs in zip(rows, rows_s):
        assert rs["dv"] == pytest.approx(r["dv"], abs=1e-4)
    with pytest.raises(ValueError, match="strains"):
        dvv.doublet_series(states, strains[:2], l0, t, window=4, step=1, fmin=0.75, fmax=2.25)


def test_no_warnings_on_clean_input(clean_pairs):
    ref, cur = clean_pairs
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dvv.mwcs_batch(ref, cur, FS, 4, 1, 0.75, 2.25, tmin=2, tmax=40)
        dvv.stretching_batch(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.02, n_stretch=101)


def test_figures_are_written(tmp_path, clean_pairs):
    from cemgran.figures import dvv as figs
    from cemgran.figures import save_figure

    e = np.array([0.0, 0.004, 0.008])
    v = np.array([2700.0, 2690.0, 2550.0])
    made = [figs.fig12_velocity(e, v, frequency_MHz=0.15),
            figs.fig13_d_macro(e, 1 - (v / v[0]) ** 2 / (1 - e), d_ave=[0.0, 0.001, 0.003]),
            figs.fig16_anisotropy(e, [0, -0.02, -0.07], [0, -0.01, -0.035])]
    rows = [{"index": i, "strain": s, "dl": -s, "dt": 0.01 * i, "dv": -s - 0.01 * i,
             "error": 1e-3 * i} for i, s in enumerate(e)]
    made.append(figs.fig14_doublet(rows, tof_stats={"strain": e, "dv": [0, -0.012, -0.03]}))
    ref, cur = clean_pairs
    made.append(figs.mwcs_diagnostic(dvv.mwcs(ref[0], cur[0], FS, 4, 1, 0.75, 2.25, tmin=2,
                                              tmax=40)))
    made.append(figs.stretching_diagnostic(dvv.stretching(ref[0], cur[0], FS, tmin=2, tmax=40,
                                                          max_stretch=0.01, n_stretch=101)))
    for i, fig in enumerate(made):
        p = save_figure(fig, tmp_path / f"f{i}.png")
        assert p.is_file() and p.stat().st_size > 5000
    with pytest.raises(ValueError, match="velocity_mps"):
        figs.fig12_velocity(e, v[:2])


def test_states_on_another_wave_mesh_are_ringed():
    from matplotlib.figure import Figure

    from cemgran.figures import dvv as figs

    ax = Figure().add_subplot()
    x, y = np.array([0.0, 1.0, 1.2, 1.4]), np.array([2700.0, 2600.0, 2500.0, 2450.0])
    figs._mark_other_wave_meshes(ax, x, y, ["graded", "graded", "uniform", "state"], 4)
    rings = {ln.get_label(): ln.get_xdata().tolist() for ln in ax.get_lines()}
    assert rings == {"probed on the state's own mesh (bamg refused the graded one)": [1.4],
                     "probed on a uniform re-mesh (bamg refused the graded one)": [1.2]}
    # each kind its own ring, told apart in the legend
    looks = {(ln.get_marker(), ln.get_mec()) for ln in ax.get_lines()}
    assert len(looks) == 2
    ax = Figure().add_subplot()
    figs._mark_other_wave_meshes(ax, x, y, ["graded"] * 4, 4)
    figs._mark_other_wave_meshes(ax, x, y, None, 4)
    assert not ax.get_lines()
    with pytest.raises(ValueError, match="wave_mesh"):
        figs._mark_other_wave_meshes(ax, x, y, ["graded"] * 3, 4)


def test_windowed_parabola_picker_ignores_numerical_ringing():
    # FEM traces ring at a few samples' period; the three-sample vertex follows the ringing.
    f, t0 = 1.5, 0.4321
    t = np.arange(0, 3, 1 / (40 * f))
    lobe = 2 * np.where((t >= t0) & (t <= t0 + 1 / f), np.sin(2 * np.pi * f * (t - t0)), 0.0)
    s = lobe + 0.03 * np.sin(2 * np.pi * 13 * f * t)
    true = t0 + 1 / (4 * f)
    windowed = dvv.first_peak_times(s, t, half_window_us=1 / (8 * f))[0]
    three = dvv.first_peak_times(s, t)[0]
    assert abs(windowed - true) * f < 5e-4           # 0.05 % of a period
    assert abs(three - true) * f > 5e-3              # what the refinement fixes
    src = np.where(t <= 1 / f, np.sin(2 * np.pi * f * t), 0.0)
    tof = dvv.time_of_flight(s, t, src, half_window_us=1 / (8 * f))
    assert tof == pytest.approx(t0, abs=5e-4 / f)
    with pytest.raises(ValueError, match="half_window_us"):
        dvv.first_peak_times(s, t, half_window_us=-1.0)


def test_figure_16_rings_the_states_of_either_direction_probed_on_another_wave_mesh():
    from cemgran.figures import dvv as figs

    e = np.array([0.0, 0.004, 0.008, 0.012])
    fig = figs.fig16_anisotropy(e, [0, -0.004, -0.088, -0.096], [0, 0.004, -0.029, -0.042],
                                wave_mesh_x=["graded", "graded", "uniform", "uniform"],
                                wave_mesh_y=["graded", "graded", "uniform", "state"])
    ax = fig.axes[0]
    rings = [(ln.get_label(), list(np.round(ln.get_xdata(), 6)),
              list(np.round(ln.get_ydata(), 6))) for ln in ax.lines if ln.get_mfc() == "none"]
    uniform = "probed on a uniform re-mesh (bamg refused the graded one)"
    own = "probed on the state's own mesh (bamg refused the graded one)"
    assert rings == [(uniform, [0.8, 1.2], [-8.8, -9.6]),       # x's two
                     (own, [1.2], [-4.2]), (uniform, [0.8], [-2.9])]   # y's
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [
        "$dV_x/V_x$", "$dV_y/V_y$", uniform, own]                # each label once
    with pytest.raises(ValueError, match="wave_mesh"):
        figs.fig16_anisotropy(e, [0, 0, 0, 0], [0, 0, 0, 0], wave_mesh_y=["graded"] * 3)


def test_figure_12_shows_the_initial_state_on_each_kind_of_mesh_used_as_a_reference():
    from cemgran.figures import dvv as figs

    e = np.array([0.0, 0.004, 0.008])
    fig = figs.fig12_velocity(e, [2615.3, 2605.9, 2384.4],
                              wave_mesh=["graded", "graded", "uniform"],
                              references={"uniform": 2563.7})
    ax, ax2 = fig.axes
    refs = [(ln.get_label(), list(ln.get_xdata()), list(ln.get_ydata())) for ln in ax.lines
            if "reference" in ln.get_label()]
    assert refs == [("initial state on a uniform re-mesh: 2564 m/s (their dV/V reference)",
                     [0.0], [2563.7])]
    assert refs[0][0] in [t.get_text() for t in ax.get_legend().get_texts()]
    assert ax2.get_ylabel() == "dV/V against the first state (%)"
    plain = figs.fig12_velocity(e, [2615.3, 2605.9, 2384.4])
    assert not [ln for ln in plain.axes[0].lines if "reference" in ln.get_label()]
    assert plain.axes[1].get_ylabel() == "dV/V (%)"


# ----------------------------------------------------------------------------- any pair of records


@pytest.mark.parametrize("seed", [80, 82])
def test_mwcs_delay_beyond_the_largest_shift_is_followed_or_refused(seed):
    """True -1.96 % on 200 µs records with 4 µs windows: from 50 µs on the delay passes a
    quarter window (the default largest shift), where a window's search only holds wrong
    cycles; the fit through them came out near 0 or positive. The windows now follow the
    delay (the sign and the value are right), or the measurement is refused."""
    eps = -0.0196
    t = np.arange(0, 200, 1 / FS)
    f, ph = modes(1, 200, seed=seed)
    rng = np.random.default_rng(seed)
    ref = coda(t, f, ph, tau=100)[0] + 0.05 * rng.standard_normal(len(t))
    cur = coda(t, f, ph, eps, tau=100)[0] + 0.05 * rng.standard_normal(len(t))
    kw = {"tmin": 60}
    m = dvv.mwcs(ref, cur, FS, 4, 1, 0.75, 2.25, **kw)
    assert m.details["widened"]
    assert abs(m.dvv - eps) < 4 * m.error and m.error < 2e-5
    assert np.max(np.abs(m.details["shift"])) > 1.0          # µs: beyond max_dt = 1
    with pytest.raises(ValueError, match=r"beyond the reach of the largest shift max_dt = 1"):
        dvv.mwcs(ref, cur, FS, 4, 1, 0.75, 2.25, on_max_shift="error", **kw)
    # a larger largest shift (and window) measures it without moving the windows
    w = dvv.mwcs(ref, cur, FS, 20, 5, 0.75, 2.25, max_dt=5, **kw)
    assert not w.details["widened"] and abs(w.dvv - eps) < 4 * w.error
    # widening never silently skips: track=False cannot follow, so it refuses
    with pytest.raises(ValueError, match="max_dt"):
        dvv.mwcs(ref, cur, FS, 4, 1, 0.75, 2.25, track=False, **kw)


def test_mwcs_window_and_step_default_from_the_band_in_any_units():
    """100 Hz records, band 2-8 Hz, no window given: 3 periods of fmin (1.5 s), half-window
    steps. The simulation's 4 µs was the default whatever the data ("0 samples")."""
    fs_hz = 100.0
    t = np.arange(0, 60, 1 / fs_hz)                       # s
    rng = np.random.default_rng(5)
    f = rng.normal(5.0, 1.2, 200)
    ph = rng.uniform(0, 2 * np.pi, 200)
    eps = 2e-3

    def sig(e):
        ts = t * (1 + e)
        return np.cos(2 * np.pi * f[:, None] * ts + ph[:, None]).sum(0) * np.exp(-ts / 30)

    tr_r = Trace(sig(0.0), header={"sampling_rate": fs_hz, "starttime": UTCDateTime(0)})
    tr_c = Trace(sig(eps), header={"sampling_rate": fs_hz, "starttime": UTCDateTime(0)})
    r = dvv.measure_pair(tr_r, tr_c, "mwcs", fmin=2, fmax=8, tmin=1)
    assert r.params["units"] == {"time": "s", "frequency": "Hz"}
    assert r.params["window"] == pytest.approx(1.5) and r.params["step"] == pytest.approx(0.75)
    assert r.params["max_dt"] == pytest.approx(0.375)
    assert set(r.params["defaults"]) == {"window", "step"}
    assert r.dvv == pytest.approx(eps, abs=5e-5)
    # no band on plain traces: one message about the band, not about a window
    with pytest.raises(ValueError, match=r"MWCS needs a frequency band: give fmin and fmax"):
        dvv.measure_pair(tr_r, tr_c, "mwcs")
    with pytest.raises(ValueError, match="do.*not apply to stretching"):
        dvv.measure_pair(tr_r, tr_c, "stretching", window=2.0)
    with pytest.raises(ValueError, match="do.*not apply to mwcs"):
        dvv.measure_pair(tr_r, tr_c, "mwcs", fmin=2, fmax=8, max_stretch=0.02)


def _brute_force_optimum(ref, cur, fs, tmin, tmax, centre, half=1e-3, step=1e-6):
    """Maximum of the direct correlation on a 1e-6 grid, with an independent interpolant
    (quintic spline) of the reference."""
    t = np.arange(len(ref)) / fs
    spl = scipy.interpolate.make_interp_spline(t, ref, k=5)
    w = (t >= tmin - 1e-9) & (t <= tmax + 1e-9)
    tw, c = t[w], cur[w] - cur[w].mean()
    grid = centre + np.arange(-half, half + step / 2, step)
    R = spl(tw[None, :] * (1 + grid[:, None]))
    R -= R.mean(axis=1, keepdims=True)
    cc = (R @ c) / np.sqrt((R * R).sum(axis=1) * (c @ c))
    return float(grid[np.argmax(cc)])


@pytest.mark.parametrize("seed", [200, 202])
def test_stretching_optimum_is_continuous_not_stuck_on_the_grid(seed):
    """A 12 µs record with a band: the grid stage's log-time step (1/(4 fmax t)) is 9e-3,
    90 trial spacings. A refinement that moves one trial spacing stops on a trial value
    (+0.250 % and +0.220 % here, 0.6 and 0.5 error bars from the optimum); the Newton
    steps reach the continuous maximum: within 0.2 error bars (in fact 1e-8) of a
    brute-force search on a 1e-6 grid."""
    eps, noise = 2.58e-3, 0.05
    t = np.arange(0, 12.04, 0.04)                         # 302 samples at 25 MHz
    f, ph = modes(1, 150, seed=seed)
    rng = np.random.default_rng(seed + 100)
    ref, cur = coda(t, f, ph, tau=6)[0], coda(t, f, ph, eps, tau=6)[0]
    ref = ref + noise * ref.std() * gaussian_noise(rng, 1, len(t), 1 / 1.5)[0]
    cur = cur + noise * ref.std() * gaussian_noise(rng, 1, len(t), 1 / 1.5)[0]
    kw = {"tmin": 1.0, "tmax": 11.0, "max_stretch": 0.05, "n_stretch": 1001, "fmin": 0.75,
          "fmax": 2.25, "prefilter": False}
    r = dvv.stretching(ref, cur, FS, **kw)
    brute = _brute_force_optimum(ref, cur, FS, 1.0, 11.0, r.dvv)
    assert abs(r.dvv - brute) < 0.2 * r.error
    assert abs(r.dvv - brute) < 2e-6
    assert abs(r.dvv - eps) < 3 * r.error
    assert r.details["n_newton"] <= 4


def test_bandpass_is_obspy_zero_phase_bandpass():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3, 2000))
    ours = dvv.bandpass(x, FS, 0.75, 2.25)
    for row, y in zip(x, ours):
        tr = Trace(row.copy(), header={"sampling_rate": FS * 1e6})
        tr.filter("bandpass", freqmin=0.75e6, freqmax=2.25e6, corners=4, zerophase=True)
        np.testing.assert_allclose(y, tr.data, rtol=0, atol=1e-12 * np.abs(tr.data).max())
    one_way = dvv.bandpass(x, FS, 0.75, 2.25, zerophase=False)
    assert np.max(np.abs(one_way - ours)) > 0.1 * np.abs(ours).max()
    with pytest.raises(ValueError, match="corners"):
        dvv.bandpass(x, FS, 0.75, 2.25, corners=0)


def test_stretching_with_a_band_filters_the_records_first():
    """Low-frequency noise outside the band: with fmin/fmax the records are band-passed
    (the result is that of the filtered records), and the estimate is then unbiased."""
    f, ph = modes(1, 200, seed=91)
    rng = np.random.default_rng(92)
    lo = np.linspace(0.05, 0.4, 30)

    def low_noise():
        p = rng.uniform(0, 2 * np.pi, lo.size)
        return np.cos(2 * np.pi * lo[:, None] * T50[None, :] + p[:, None]).sum(0) / 3

    eps = 1e-3
    ref = coda(T50, f, ph)[0] + low_noise()
    cur = coda(T50, f, ph, eps)[0] + low_noise()
    kw = {"tmin": 2, "tmax": 40, "max_stretch": 0.02, "n_stretch": 401, "fmin": 0.75,
          "fmax": 2.25}
    r = dvv.stretching(ref, cur, FS, **kw)
    assert r.params["filter"] and "zero phase" in r.params["filter_kind"]
    pre = dvv.stretching(dvv.bandpass(ref, FS, 0.75, 2.25), dvv.bandpass(cur, FS, 0.75, 2.25),
                         FS, prefilter=False, **kw)
    assert r.dvv == pytest.approx(pre.dvv, abs=1e-12) and r.cc == pytest.approx(pre.cc)
    assert abs(r.dvv - eps) < 3 * r.error
    raw = dvv.stretching(ref, cur, FS, prefilter=False, allow_low_cc=True, **kw)
    assert not raw.params["filter"] and abs(raw.dvv - eps) > 5 * r.error


def test_definitions_convert_exactly():
    eps = np.array([-0.05, -1e-3, 0.0, 2e-3, 0.07])
    err = np.full(5, 1e-4)
    for d in dvv.DEFINITIONS:
        v, e = dvv.convert_dvv(eps, d, err)
        back, eb = dvv.convert_dvv(v, "ratio", e, source=d)
        np.testing.assert_allclose(back, eps, rtol=0, atol=1e-15)
        np.testing.assert_allclose(eb, err, rtol=1e-12)
    # the definitions: r = v_cur/v_ref = 1 + eps, d = 1 - t_cur/t_ref = 1 - 1/r
    r = 1 + eps
    np.testing.assert_allclose(dvv.convert_dvv(eps, "log")[0], np.log(r), atol=1e-16)
    np.testing.assert_allclose(dvv.convert_dvv(eps, "dt_over_t")[0], 1 - 1 / r, atol=1e-16)
    dmid = dvv.convert_dvv(eps, "dt_over_t_mid")[0]
    np.testing.assert_allclose(dmid, 2 * eps / (2 + eps), atol=1e-16)
    # MWCS's slope a = dt/t at the midpoint is exactly -dt_over_t_mid
    np.testing.assert_allclose(dvv.dt_over_t_to_dvv(-dmid), eps, atol=1e-15)
    # a SeisMIC-style stretch of the time axis by e^x is recovered as x by "log"
    x = 3e-3
    f, ph = modes(1, 200, seed=95)
    ref, cur = coda(T50, f, ph)[0], coda(T50, f, ph, math.expm1(x))[0]
    s = dvv.stretching(ref, cur, FS, tmin=2, tmax=40, max_stretch=0.02, n_stretch=401)
    lg = s.converted("log")
    assert lg.definition == "log" and lg.dvv == pytest.approx(x, abs=1e-7)
    assert lg.error == pytest.approx(s.error / (1 + s.dvv), rel=1e-12)
    j = lg.to_dict(details=False)
    assert j["definition"] == "log" and "SeisMIC" in j["definition_formula"]
    with pytest.raises(ValueError, match="definition = 'msnoise'"):
        dvv.convert_dvv(0.01, "msnoise")
