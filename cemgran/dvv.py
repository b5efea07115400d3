"""Velocity-change measurement: time of flight, stretching, moving-window cross-spectrum.

Pure numerics on numpy arrays (any consistent unit system: give the sampling rate in
1/time-unit and every time in that unit; cemgran uses µs and MHz), batch versions that
vectorise across traces, and thin wrappers on obspy ``Trace`` objects (seconds and Hz).

Conventions (checked both ways by the tests)
-------------------------------------------
* ``dvv`` is the relative velocity change of the *current* medium with respect to the
  *reference*, a fraction, **positive when the current medium is faster** (its waveform
  arrives earlier).
* Stretching model: ``cur(t) = ref(t (1 + eps))``; a homogeneous velocity change
  ``v_cur = v_ref (1 + eps)`` compresses every arrival time by ``1/(1 + eps)``, so
  ``dvv = eps`` exactly (no first-order approximation).
* MWCS: ``dt = t_cur - t_ref`` (positive when the current arrives later);
  ``a = dt/t`` is the slope of the regression through the origin of ``dt`` on the
  windows' lapse times, which lie midway between the reference and current arrivals
  (both traces share each window); ``dvv = -2a / (2 + a)``, the exact inverse of that
  midpoint convention (``≈ -a``).
* Times are *acoustic* lapse times, zero at the excitation: ``t0`` is the time of the
  first sample. Stretching is about that origin, not about the first sample.
* That ``dvv`` is the velocity ratio minus one; SeisMIC's log ratio and MSNoise's
  ``-dt/t`` are other definitions, converted exactly by :func:`convert_dvv`
  (:data:`DEFINITIONS`; ``docs/dvv.md``).

Checks that keep a number from being silently wrong: stretching band-passes the records
(zero phase) when given a band, refines to the continuous optimum, flags an optimum on
the search bound and refuses a correlation below :data:`LOW_CC` (single pairs); MWCS
follows, or refuses, delays beyond the largest shift of a window (a global stretch guide,
then the fitted line, are checked against it: :func:`mwcs_batch`).

Reference-tool pitfalls avoided here (DESIGN.md, each has a test in ``tests/test_dvv.py``):
the phase is never unwrapped from DC: each window's delay starts from the maximum of
the weighted phase-only cross-correlation over the band bins (no free phase, i.e. the
fit through the origin), taken within half a period of the line that maximises the
summed correlation of all windows (no cycle jumps for large δt), and is refined by
fitting the phase residual wrapped about the current model, inside ``[fmin, fmax]``
only (MSNoise unwrapped from DC: cycle slips);
one weight vector ``w = 1/σ²`` (up to a constant) serves the slope *and* its error
(MSNoise mixed ``1/σ`` and ``1/σ²``); window centres come from the actual sample indices
(wrong when ``step·fs`` is not an integer); ``dt`` and its error are in time units, never
samples; the final error propagates the per-window errors and is only *inflated* by the
scatter (``obspy.signal.regression.linear_regression`` scales by the residuals alone,
giving zero on noise-free data), and by the correlation of overlapping windows.

Two biases of the textbook MWCS are removed (a pure shift shows them, 1-2 % low):
the phase of a tapered, smoothed spectrum belongs to the power-weighted *reassigned*
frequency of its bin (Auger & Flandrin 1995), not the bin frequency; and the delay of a
window belongs to the centroid of its tapered derivative energy, not its geometric
centre, when the coda decays inside it (``time_reference="centre"`` restores the latter).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft as sfft
import scipy.ndimage as ndi
import scipy.signal
import scipy.sparse as sps

__all__ = [
    "DEFINITIONS",
    "LOW_CC",
    "MWCS_PERIODS",
    "DvvResult",
    "bandpass",
    "convert_dvv",
    "doublet_series",
    "dt_over_t_to_dvv",
    "dt_regression",
    "first_peak_times",
    "default_units",
    "measure_pair",
    "mwcs",
    "mwcs_batch",
    "mwcs_defaults",
    "stretching",
    "stretching_batch",
    "time_of_flight",
    "tof_statistics",
    "velocity",
    "weaver_error",
]

# ----------------------------------------------------------------------------- results


def _jsonable(value: Any) -> Any:
    """numpy scalars/arrays → Python; NaN/inf → None (JSON has neither)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


DEFINITIONS = {
    "ratio": "v_cur/v_ref - 1 = d/(1-d) (cemgran, exact)",
    "log": "ln(v_cur/v_ref) = -ln(1-d) (SeisMIC's stretching)",
    "dt_over_t": "-dt/t = d (MSNoise's -dt/t, the reference's lapse time)",
    "dt_over_t_mid": "-dt/t = 2d/(2-d) with t midway between the two arrivals "
                     "(MSNoise's window centres)",
}
"""The dv/v definitions :func:`convert_dvv` converts between, exactly. ``d = 1 -
t_cur/t_ref`` is the relative shortening of the arrival times (a homogeneous change scales
every lapse time by ``v_ref/v_cur``). They agree to first order and differ by about
``d²/2`` (5e-5 at 1 %)."""


def convert_dvv(value: Any, definition: str, error: Any = None,
                source: str = "ratio") -> tuple[Any, Any]:
    """A dv/v (and its one-sigma error) in another definition of :data:`DEFINITIONS`.

    Parameters
    ----------
    value : float or array
        dv/v in the ``source`` definition (fraction).
    definition : str
        Target definition.
    error : float or array, optional
        One-sigma error of ``value``; propagated with the derivative of the conversion.
    source : str
        Definition of ``value`` (default cemgran's ``"ratio"``).

    Returns
    -------
    (value, error)
        ``error`` is None when not given.
    """
    for name, d in (("definition", definition), ("source", source)):
        if d not in DEFINITIONS:
            raise ValueError(f"{name} = {d!r} is invalid; allowed: "
                             + ", ".join(repr(k) for k in DEFINITIONS))
    x = np.asarray(value, float)
    # to the velocity ratio r = v_cur/v_ref (and dr/dx)
    if source == "ratio":
        r, drdx = 1 + x, np.ones_like(x)
    elif source == "log":
        r = np.exp(x)
        drdx = r
    elif source == "dt_over_t":
        r = 1 / (1 - x)
        drdx = r * r
    else:
        r = (2 + x) / (2 - x)
        drdx = 4 / (2 - x) ** 2
    if definition == "ratio":
        y, dydr = r - 1, np.ones_like(r)
    elif definition == "log":
        y, dydr = np.log(r), 1 / r
    elif definition == "dt_over_t":
        y, dydr = 1 - 1 / r, 1 / (r * r)
    else:
        y, dydr = 2 * (r - 1) / (r + 1), 4 / (r + 1) ** 2
    e = None if error is None else np.abs(dydr * drdx) * np.asarray(error, float)
    if np.ndim(value) == 0:
        y = float(y)
        e = None if e is None else float(e)
    return y, e


@dataclass
class DvvResult:
    """One dv/v measurement with its provenance.

    Attributes
    ----------
    dvv : float
        Relative velocity change (fraction), positive when the current medium is faster.
    error : float
        One-sigma error of ``dvv`` (stretching: Weaver et al. 2011; MWCS: propagated
        regression error).
    method : str
        ``"stretching"`` or ``"mwcs"``.
    cc : float or None
        Correlation coefficient after stretching (stretching only).
    coherence : float or None
        Mean coherence of the windows used (MWCS only).
    params : dict
        Every parameter of the measurement, with its unit.
    details : dict
        Method-specific arrays: stretching ``eps_grid``, ``cc_grid``; MWCS ``times``,
        ``dt``, ``dt_error``, ``window_coherence``, ``used``, ``dt_over_t``.
    definition : str
        The definition of ``dvv`` (a key of :data:`DEFINITIONS`; ``"ratio"``, cemgran's).
    at_bound : bool or None
        Stretching: the optimum lies on the search bound ``±max_stretch`` (the true
        change may be beyond it).
    """

    dvv: float
    error: float
    method: str
    cc: float | None = None
    coherence: float | None = None
    params: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)
    definition: str = "ratio"
    at_bound: bool | None = None

    def converted(self, definition: str) -> DvvResult:
        """The same measurement in another definition (:func:`convert_dvv`, exact)."""
        v, e = convert_dvv(self.dvv, definition, self.error, source=self.definition)
        return dataclasses.replace(self, dvv=v, error=e, definition=definition,
                                   params=dict(self.params))

    def to_dict(self, details: bool = True) -> dict:
        """A JSON-ready dict (numpy → Python, non-finite → None)."""
        d = {"dvv": self.dvv, "error": self.error, "method": self.method,
             "definition": self.definition,
             "definition_formula": DEFINITIONS.get(self.definition)}
        if self.cc is not None:
            d["cc"] = self.cc
        if self.coherence is not None:
            d["coherence"] = self.coherence
        if self.at_bound is not None:
            d["at_bound"] = self.at_bound
        d["params"] = self.params
        if details:
            d["details"] = self.details
        return _jsonable(d)


# ----------------------------------------------------------------------------- validation


def _as_traces(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a 1-D trace or a 2-D array (traces × samples), "
                         f"got shape {a.shape}")
    if a.shape[1] < 2:
        raise ValueError(f"{name}: needs at least 2 samples, got {a.shape[1]}")
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise ValueError(f"{name}: contains {bad} NaN/inf sample(s); allowed: finite values")
    return a


def _as_pair(ref: Any, cur: Any) -> tuple[np.ndarray, np.ndarray]:
    R = _as_traces(ref, "ref")
    C = _as_traces(cur, "cur")
    if R.shape[1] != C.shape[1]:
        raise ValueError(f"ref and cur have different lengths ({R.shape[1]} vs {C.shape[1]} "
                         "samples); allowed: equal lengths")
    if R.shape[0] != C.shape[0]:
        if R.shape[0] == 1:
            R = np.broadcast_to(R, C.shape)
        else:
            raise ValueError(f"ref has {R.shape[0]} traces and cur {C.shape[0]}; allowed: "
                             "equal counts or a single reference")
    return R, C


def _positive(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} is invalid; allowed: a positive number") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} = {value!r} is invalid; allowed: a positive finite number")
    return v


def _check_band(fmin: float | None, fmax: float | None, fs: float,
                required: bool) -> tuple[float | None, float | None]:
    if fmin is None and fmax is None and not required:
        return None, None
    if fmin is None or fmax is None:
        raise ValueError(f"fmin = {fmin!r}, fmax = {fmax!r}: give both band edges")
    fmin, fmax = float(fmin), float(fmax)
    nyq = fs / 2
    if not (math.isfinite(fmin) and math.isfinite(fmax)):
        raise ValueError(f"band [{fmin}, {fmax}] is invalid; allowed: finite values")
    if fmin < 0:
        raise ValueError(f"fmin = {fmin} is invalid; allowed: 0 <= fmin < fmax")
    if fmax <= fmin:
        raise ValueError(f"fmin = {fmin} >= fmax = {fmax}; allowed: fmin < fmax")
    if fmax > nyq * (1 + 1e-12):
        raise ValueError(f"fmax = {fmax} is above the Nyquist frequency {nyq} "
                         f"(sampling rate {fs}); allowed: fmax <= {nyq}")
    return fmin, fmax


def _window_indices(tmin: float, tmax: float, t0: float, fs: float, n: int) -> tuple[int, int]:
    """First and last sample index inside [tmin, tmax]."""
    if not tmin < tmax:
        raise ValueError(f"tmin = {tmin} >= tmax = {tmax}; allowed: tmin < tmax")
    i0 = max(0, math.ceil((tmin - t0) * fs - 1e-9))
    i1 = min(n - 1, math.floor((tmax - t0) * fs + 1e-9))
    if i1 - i0 + 1 < 8:
        raise ValueError(f"empty window: [tmin, tmax] = [{tmin}, {tmax}] holds "
                         f"{max(0, i1 - i0 + 1)} samples of the record "
                         f"[{t0}, {t0 + (n - 1) / fs}]; allowed: >= 8")
    return i0, i1


# ----------------------------------------------------------------------------- time of flight


def _parabolic_peak(y: np.ndarray, i: np.ndarray) -> np.ndarray:
    """Sub-sample offset of an extremum at index i (rows of y), from a parabola."""
    n = y.shape[1]
    rows = np.arange(y.shape[0])
    inner = (i > 0) & (i < n - 1)
    ii = np.clip(i, 1, n - 2)
    ym, y0, yp = y[rows, ii - 1], y[rows, ii], y[rows, ii + 1]
    den = ym - 2 * y0 + yp
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(den != 0, 0.5 * (ym - yp) / den, 0.0)
    off = np.clip(off, -0.5, 0.5)
    return np.where(inner, off, 0.0)


def _lsq_parabola_peak(y: np.ndarray, i: np.ndarray, m: int, iterations: int = 3
                       ) -> np.ndarray:
    """Sub-sample position (index units) of the maximum near index i of each row of y.

    A least-squares parabola over the 2m+1 samples around the estimate, re-centred and
    refitted: unlike the three-sample vertex it averages out ringing of a period of a
    few samples (a ±1/8-period window suits a single-sine pulse). Rows whose window
    leaves the record, or whose fit is not concave, keep the three-sample estimate.
    """
    n = y.shape[1]
    rows = np.arange(y.shape[0])
    k = np.arange(-m, m + 1, dtype=float)
    pinv = np.linalg.pinv(np.vander(k, 3, increasing=True))      # (3, 2m+1): a, b, c
    pos = i + _parabolic_peak(y, i)
    ok = np.ones(len(i), dtype=bool)
    for _ in range(iterations):
        c = np.rint(pos).astype(int)
        inside = (c - m >= 0) & (c + m <= n - 1)
        cc = np.clip(c, m, n - 1 - m)
        coef = y[rows[:, None], cc[:, None] + k.astype(int)[None, :]] @ pinv.T
        concave = coef[:, 2] < 0
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.where(concave, -coef[:, 1] / (2 * coef[:, 2]), 0.0)
        good = inside & concave & (np.abs(off) <= m)
        ok &= good
        pos = np.where(good, cc + off, pos)
    return np.where(ok, pos, i + _parabolic_peak(y, i))


def _uniform_step(time: np.ndarray, name: str = "time_us") -> tuple[float, float]:
    t = np.asarray(time, dtype=float)
    if t.ndim != 1 or t.size < 3:
        raise ValueError(f"{name}: expected a 1-D array of >= 3 times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: contains NaN/inf")
    d = np.diff(t)
    dt = float(np.mean(d))
    if dt <= 0 or np.max(np.abs(d - dt)) > 1e-6 * dt:
        raise ValueError(f"{name}: samples must be uniformly spaced and increasing "
                         f"(steps range {d.min()}..{d.max()})")
    return float(t[0]), dt


def first_peak_times(traces: Any, time_us: Any, threshold: float = 0.5,
                     half_window_us: float | None = None) -> np.ndarray:
    """Time of the first peak of each trace: first extremum with |x| >= threshold·max|x|.

    Parameters
    ----------
    traces : array (nt,) or (n, nt)
    time_us : array (nt,)
        Uniform sample times.
    threshold : float
        Fraction of each trace's maximum |amplitude| in (0, 1].
    half_window_us : float, optional
        Refine with a least-squares parabola over ±half_window_us around the peak
        (``1/(8f)`` for a single-sine pulse of frequency f); default: the three-sample
        parabola, which follows numerical ringing.

    Returns
    -------
    ndarray (n,)
        Peak times with sub-sample refinement; NaN for an all-zero trace.
    """
    X = _as_traces(traces, "traces")
    t0, dt = _uniform_step(time_us)
    if X.shape[1] != len(time_us):
        raise ValueError(f"traces have {X.shape[1]} samples but time_us has {len(time_us)}")
    if not (0 < threshold <= 1):
        raise ValueError(f"threshold = {threshold} is invalid; allowed: 0 < threshold <= 1")
    A = np.abs(X)
    amax = A.max(axis=1)
    left = np.empty_like(A, dtype=bool)
    right = np.empty_like(A, dtype=bool)
    left[:, 0] = True
    left[:, 1:] = A[:, 1:] >= A[:, :-1]
    right[:, -1] = True
    right[:, :-1] = A[:, :-1] > A[:, 1:]
    cand = left & right & (A >= threshold * amax[:, None]) & (A > 0)
    has = cand.any(axis=1)
    i = np.argmax(cand, axis=1)
    rows = np.arange(X.shape[0])
    sgn = np.sign(X[rows, i])
    if half_window_us is None:
        pos = i + _parabolic_peak(X * sgn[:, None], i)
    else:
        m = max(1, int(round(_positive("half_window_us", half_window_us) / dt)))
        pos = _lsq_parabola_peak(X * sgn[:, None], i, m)
    out = t0 + pos * dt
    return np.where(has & (amax > 0), out, np.nan)


def time_of_flight(trace: Any, time_us: Any, source: Any = None,
                   threshold: float = 0.5, half_window_us: float | None = None) -> float:
    """Time of flight from the first peak, µs.

    Parameters
    ----------
    trace : array (nt,)
        Received signal (e.g. the summed trace along the reception wall).
    time_us : array (nt,)
        Sample times, µs (uniform).
    source : array (nt,), optional
        Emitted pulse on the same time axis; its first peak is subtracted.
    threshold : float
        The first peak is the first extremum whose |amplitude| exceeds
        ``threshold × max|trace|`` (same rule on the source).
    half_window_us : float, optional
        Half-width of the least-squares parabola refining both peaks (see
        :func:`first_peak_times`).

    Returns
    -------
    float
        ``t_peak(trace) - t_peak(source)`` (or ``t_peak(trace)``), µs, sub-sample
        (parabolic refinement).
    """
    x = np.asarray(trace, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"trace: expected 1-D, got shape {x.shape}")
    tp = first_peak_times(x, time_us, threshold, half_window_us)[0]
    if not np.isfinite(tp):
        raise ValueError("trace is identically zero: no first peak")
    if source is not None:
        s = np.asarray(source, dtype=float)
        if s.shape != x.shape:
            raise ValueError(f"source shape {s.shape} differs from trace shape {x.shape}")
        ts = first_peak_times(s, time_us, threshold, half_window_us)[0]
        if not np.isfinite(ts):
            raise ValueError("source is identically zero: no first peak")
        tp -= ts
    return float(tp)


def tof_statistics(traces: Any, time_us: Any, source: Any = None,
                   threshold: float = 0.5, half_window_us: float | None = None,
                   guide_us: float | None = None, search_us: float | None = None) -> dict:
    """Time-of-flight statistics over receivers.

    All-zero traces (receivers where the wall meets no bead) are left out.

    Parameters
    ----------
    traces, time_us, source, threshold, half_window_us
        As in :func:`time_of_flight`.
    guide_us : float, optional
        Absolute time of the coherent arrival (e.g. the first peak of the summed trace).
        Each receiver's first peak is then searched in ``guide_us ± search_us`` only,
        with the threshold relative to the largest amplitude there. Without it, a
        receiver whose coherent arrival is weaker than ``threshold`` times a later coda
        peak is picked on the coda (on the undamaged ``paper`` sample at 0.15 MHz, 5 %
        of the receivers are picked more than 0.7 µs late and the mean velocity is 10 %
        below the summed trace's).
    search_us : float, optional
        Half-width of that search window (default: none, the whole record).

    Returns
    -------
    dict
        ``mean``, ``std`` (sample standard deviation), ``median``, ``n`` (receivers
        used), ``sem`` (std/√n), ``tof`` (per-receiver array, NaN where left out), µs.
    """
    X = _as_traces(traces, "traces")
    Xw, tw = X, time_us                   # the part of the record searched for the peaks
    if guide_us is not None:
        if search_us is None:
            raise ValueError("tof_statistics: guide_us needs search_us (the window half-width)")
        t = np.asarray(time_us, dtype=float)
        inside = (t >= guide_us - _positive("search_us", search_us)) & (t <= guide_us + search_us)
        if inside.sum() < 3:
            raise ValueError(f"tof_statistics: the window {guide_us} ± {search_us} µs holds "
                             f"{int(inside.sum())} samples of the record "
                             f"[{t[0]}, {t[-1]}] µs; at least 3 are needed")
        Xw, tw = X[:, inside], t[inside]
    tp = first_peak_times(Xw, tw, threshold, half_window_us)
    if source is not None:
        ts = time_of_flight(np.asarray(source, float), time_us, None, threshold, half_window_us)
        tp = tp - ts
    ok = np.isfinite(tp)
    n = int(ok.sum())
    if n == 0:
        raise ValueError("tof_statistics: every trace is identically zero")
    mean = float(np.mean(tp[ok]))
    std = float(np.std(tp[ok], ddof=1)) if n > 1 else 0.0
    return {"mean": mean, "std": std, "median": float(np.median(tp[ok])), "n": n,
            "sem": std / math.sqrt(n), "tof": tp}


def velocity(thickness: Any, tof: Any) -> np.ndarray | float:
    """Velocity = thickness / time of flight (mm/µs = km/s with mm and µs)."""
    th = np.asarray(thickness, float)
    tf = np.asarray(tof, float)
    if np.any(tf <= 0) or np.any(th <= 0):
        raise ValueError("velocity: thickness and time of flight must be positive")
    v = th / tf
    return float(v) if v.ndim == 0 else v


# ----------------------------------------------------------------------------- interpolation


def _keys_weights(f: np.ndarray) -> tuple[np.ndarray, ...]:
    """Keys (a = -1/2, Catmull-Rom) cubic convolution weights for taps i-1..i+2."""
    f2, f3 = f * f, f * f * f
    return ((-f3 + 2 * f2 - f) / 2, (3 * f3 - 5 * f2 + 2) / 2,
            (-3 * f3 + 4 * f2 + f) / 2, (f3 - f2) / 2)


def _keys_matrix(x: np.ndarray, n: int) -> sps.csr_matrix:
    """Sparse (len(x) × n) matrix evaluating a sampled signal at fractional indices x."""
    i = np.floor(x).astype(np.int64)
    f = x - i
    w = _keys_weights(f)
    rows = np.repeat(np.arange(len(x)), 4)
    cols = np.clip(np.stack([i - 1, i, i + 1, i + 2], axis=1), 0, n - 1).ravel()
    data = np.stack(w, axis=1).ravel()
    return sps.csr_matrix((data, (rows, cols)), shape=(len(x), n))


def _keys_gather(y: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Catmull-Rom interpolation of rows y (n, m) at fractional positions p (n, k)."""
    m = y.shape[1]
    i = np.floor(p).astype(np.int64)
    f = p - i
    rows = np.arange(y.shape[0])[:, None]
    out = np.zeros(p.shape)
    for w, d in zip(_keys_weights(f), (-1, 0, 1, 2)):
        out += w * y[rows, np.clip(i + d, 0, m - 1)]
    return out


class _Spline3:
    """Cubic B-spline interpolants of many rows, evaluated with derivatives.

    Coefficients from ``scipy.ndimage.spline_filter1d`` (mirror boundaries), turned once
    into the power-basis cubic of every sample interval (one table per power): an
    evaluation is four gathers and a Horner scheme. ``shared=True`` (a single row) serves
    positions of any number of rows (one reference against many current traces).
    """

    def __init__(self, Y: np.ndarray, shared: bool = False):
        coef = ndi.spline_filter1d(Y, order=3, axis=1, mode="mirror")
        c = np.pad(coef, ((0, 0), (1, 2)), mode="reflect")        # taps i-1 .. i+2
        c0, c1, c2, c3 = (c[:, k:k + Y.shape[1]] for k in range(4))
        a3 = (-c0 + 3 * c1 - 3 * c2 + c3) / 6
        # value a0 + f(a1 + f(a2 + f a3)), derivative a1 + f(2a2 + 3 f a3), second 2a2 + 6 f a3
        self.p = [((c0 + 4 * c1 + c2) / 6).ravel(), ((c2 - c0) / 2).ravel(),
                  ((c0 - 2 * c1 + c2) / 2).ravel(), a3.ravel(), (c0 - 2 * c1 + c2).ravel(),
                  (3 * a3).ravel(), (6 * a3).ravel()]
        self.n = Y.shape[1]
        self.shared = bool(shared)

    def __call__(self, x: np.ndarray, deriv: int = 0,
                 rows: np.ndarray | None = None) -> list[np.ndarray]:
        """Values (and first/second derivatives, per sample) at positions x (rows, ...).

        ``rows`` selects the interpolants of x's rows (default: row k for x[k]).
        """
        x = np.clip(x, 0.0, self.n - 1.0)
        i = np.minimum(x.astype(np.int64), self.n - 2)
        f = x - i
        if not self.shared:
            r = np.arange(x.shape[0]) if rows is None else np.asarray(rows)
            i += (r * self.n).reshape((-1,) + (1,) * (x.ndim - 1))
        p0, p1, p2, p3, q2, q3, s3 = self.p
        out = [p0.take(i) + f * (p1.take(i) + f * (p2.take(i) + f * p3.take(i)))]
        if deriv >= 1:
            b2, b3 = q2.take(i), q3.take(i)
            out.append(p1.take(i) + f * (b2 + f * b3))
        if deriv >= 2:
            out.append(b2 + f * s3.take(i))
        return out


# ----------------------------------------------------------------------------- stretching


def weaver_error(cc: Any, tmin: float, tmax: float, fc: Any, bandwidth: Any) -> np.ndarray:
    """Stretching error of Weaver et al. (2011), a fraction.

    ``rms(eps) = sqrt(1 - X²)/(2X) · sqrt(6 sqrt(π/2) T / (ωc² (t2³ - t1³)))`` with
    ``X = cc``, ``T = 1/bandwidth``, ``ωc = 2π fc``, ``[t1, t2] = [tmin, tmax]`` (lapse
    times from the origin). It assumes a Gaussian power spectrum
    ``exp(-π² T² (f - fc)²)``; ``bandwidth = fmax - fmin`` is the usual choice.
    Returns inf where ``cc <= 0``.
    """
    X = np.clip(np.asarray(cc, float), -1.0, 1.0)
    T = 1.0 / np.asarray(bandwidth, float)
    wc = 2 * np.pi * np.asarray(fc, float)
    t1, t2 = min(tmin, tmax), max(tmin, tmax)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = (np.sqrt(1 - X ** 2) / (2 * X)
             * np.sqrt(6 * np.sqrt(np.pi / 2) * T / (wc ** 2 * (t2 ** 3 - t1 ** 3))))
    return np.where(X > 0, e, np.inf)


def _spectral_centroid(W: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Power-weighted centre frequency and Weaver-equivalent bandwidth of windowed rows.

    For a Gaussian power spectrum of standard deviation σ_f the Weaver T is
    1/(√2 π σ_f); the returned bandwidth is √2 π σ_f, so that T = 1/bandwidth.
    """
    W = W - W.mean(axis=1, keepdims=True)
    nf = sfft.next_fast_len(W.shape[1])
    P = np.abs(sfft.rfft(W * np.hanning(W.shape[1]), n=nf, axis=1)) ** 2
    f = np.arange(P.shape[1]) * fs / nf
    tot = P.sum(axis=1)
    fc = (P * f).sum(axis=1) / tot
    var = (P * (f[None, :] - fc[:, None]) ** 2).sum(axis=1) / tot
    return fc, np.sqrt(2) * np.pi * np.sqrt(var)


LOW_CC = 0.5
"""Smallest correlation coefficient after stretching accepted by :func:`stretching` and
:func:`measure_pair` (``allow_low_cc`` lifts it). Two records of one coda with independent
noise of the coda's power correlate at 0.5; below that the noise dominates the match, a
secondary maximum (a stretch one period off) can win, and Weaver's error, derived for a
small perturbation, no longer describes the scatter."""


def bandpass(x: Any, fs: float, fmin: float, fmax: float, corners: int = 4,
             zerophase: bool = True) -> np.ndarray:
    """Butterworth band-pass of each row, as obspy's ``Trace.filter("bandpass", ...)``.

    The same filter as obspy's (``corners`` poles per band edge, second-order sections),
    run forward then backward when ``zerophase`` (no phase shift, twice the attenuation;
    no padding, as obspy). ``fmin = 0`` gives a low-pass and ``fmax`` at the Nyquist
    frequency a high-pass, as obspy does.

    Parameters
    ----------
    x : array (nt,) or (n, nt)
    fs : float
        Sampling rate (1/time unit).
    fmin, fmax : float
        Band edges (frequency unit = 1/time unit), ``0 <= fmin < fmax <= fs/2``.
    corners : int
        Filter order per edge (>= 1).
    zerophase : bool
        Forward-backward filtering.
    """
    fs = _positive("fs", fs)
    fmin, fmax = _check_band(fmin, fmax, fs, required=True)
    corners = int(corners)
    if corners < 1:
        raise ValueError(f"corners = {corners} is invalid; allowed: integer >= 1")
    nyq = fs / 2
    if fmax >= nyq * (1 - 1e-9):
        if fmin <= 0:
            return np.array(x, dtype=float)
        sos = scipy.signal.butter(corners, fmin, "highpass", fs=fs, output="sos")
    elif fmin <= 0:
        sos = scipy.signal.butter(corners, fmax, "lowpass", fs=fs, output="sos")
    else:
        sos = scipy.signal.butter(corners, [fmin, fmax], "bandpass", fs=fs, output="sos")
    y = scipy.signal.sosfilt(sos, np.asarray(x, dtype=float), axis=-1)
    if zerophase:
        y = scipy.signal.sosfilt(sos, y[..., ::-1], axis=-1)[..., ::-1]
    return np.ascontiguousarray(y)


def stretching_batch(ref: Any, cur: Any, fs: float, tmin: float | None = None,
                     tmax: float | None = None, max_stretch: float = 0.05,
                     n_stretch: int = 1001, fmin: float | None = None,
                     fmax: float | None = None, t0: float = 0.0, refine: bool = True,
                     oversample: float = 1.0, log_ratio: float = 16.0,
                     chunk: int = 64, prefilter: bool = True, corners: int = 4,
                     min_cc: float = LOW_CC) -> dict:
    """Stretching on many trace pairs at once (vectorised across traces).

    Model ``cur(t) = ref(t (1 + eps))``; ``dvv = eps``. With a band (``fmin``, ``fmax``)
    both records are first band-passed, zero phase (:func:`bandpass`, as obspy's
    ``filter("bandpass", zerophase=True)``), unless ``prefilter=False``. For every pair the
    normalised correlation coefficient (Pearson, over the lapse-time window ``[tmin, tmax]``
    of the current trace) is evaluated at ``n_stretch`` trial values evenly spaced in
    ``[-max_stretch, max_stretch]``; the best trial is then refined to the continuous
    maximum by Newton steps on the correlation of the current trace with the reference
    evaluated by cubic B-spline interpolation (analytic derivatives), iterated until the
    next correction is below a hundredth of the error bar (quadratic convergence: two
    steps, rarely three).

    Grid stage: in log time ``u = ln t`` a stretch is a shift, so the correlation at all
    trial stretches is a cross-correlation computed by FFT for every trace at once
    (cost independent of ``n_stretch``). Both traces are resampled onto a uniform
    ``u`` grid by one sparse Keys-cubic matrix applied to all traces; the integrals
    carry the Jacobian ``dt = e^u du``; the grid correlation, sampled at steps ``du``,
    is interpolated (Catmull-Rom) to the trial values. The grid stage starts the window
    at ``max(tmin, tmax/log_ratio)`` (early lapse times barely constrain a stretch);
    the refinement and the reported ``cc`` use the full window. A single reference
    against many current traces is resampled, transformed and interpolated once.

    Parameters
    ----------
    ref, cur : array (nt,) or (n, nt)
        Reference and current traces (a single reference is broadcast).
    fs : float
        Sampling rate (1/time unit).
    tmin, tmax : float, optional
        Lapse-time window (same unit as 1/fs), ``0 <= tmin < tmax``. Defaults: the
        longest window whose stretched reference stays inside the record.
    max_stretch : float
        Largest |eps| searched, in (0, 0.5).
    n_stretch : int
        Number of trial stretches (>= 3).
    fmin, fmax : float, optional
        Band (frequency unit = 1/time unit): the band-pass, and the Weaver error
        (``fc = (fmin+fmax)/2``, ``T = 1/(fmax-fmin)``); without a band, nothing is
        filtered and the error uses the centroid and width of each reference's power
        spectrum in the window.
    t0 : float
        Lapse time of the first sample.
    refine : bool
        Refine the grid maximum (otherwise ``dvv`` is the best trial value).
    oversample : float
        Log-grid density: the ``u`` step at ``tmax`` is ``1/(rate·oversample)`` in time,
        ``rate = fs``, or ``min(fs, 4 fmax)`` when a band is given.
    log_ratio : float
        The grid stage uses ``[max(tmin, tmax/log_ratio), tmax]``.
    chunk : int
        Traces processed together: 64 keeps a chunk's arrays in cache (1000 × 4000
        samples: 0.28 CPU-s against 0.44 with 256).
    prefilter : bool
        Band-pass the records when a band is given (default); False keeps them as they
        are (already filtered data, or to reproduce a tool that does not filter).
    corners : int
        Order of the Butterworth band-pass per band edge (obspy's default, 4).
    min_cc : float
        Rows whose ``cc`` after stretching is below it are flagged in ``low_cc``
        (default :data:`LOW_CC`).

    Returns
    -------
    dict
        ``dvv``, ``error``, ``cc`` (after stretching), ``cc0`` (before), ``at_bound``
        (the grid maximum on the edge of the search range, or the refined optimum on
        the bound), ``low_cc``, ``fc``, ``bandwidth``, ``eps_grid``, ``cc_grid``
        (n × n_stretch), ``n_newton`` (steps taken), ``params``.
    """
    single = np.ndim(ref) == 1 or (np.ndim(ref) == 2 and np.shape(ref)[0] == 1
                                   and np.ndim(cur) == 2 and np.shape(cur)[0] > 1)
    R, C = _as_pair(ref, cur)
    fs = _positive("fs", fs)
    ntr, n = C.shape
    max_stretch = float(max_stretch)
    if not (0 < max_stretch < 0.5):
        raise ValueError(f"max_stretch = {max_stretch} is invalid; allowed: 0 < max_stretch < 0.5")
    n_stretch = int(n_stretch)
    if n_stretch < 3:
        raise ValueError(f"n_stretch = {n_stretch} is invalid; allowed: >= 3")
    if not (0 <= float(min_cc) <= 1):
        raise ValueError(f"min_cc = {min_cc} is invalid; allowed: 0 <= min_cc <= 1")
    fmin, fmax = _check_band(fmin, fmax, fs, required=False)
    t0 = float(t0)
    t_last = t0 + (n - 1) / fs
    if tmin is None:
        tmin = max(t0, 0.0) / (1 - max_stretch)
    if tmax is None:
        tmax = (t_last - 2 / fs) / (1 + max_stretch)
    tmin, tmax = float(tmin), float(tmax)
    if tmin < 0:
        raise ValueError(f"tmin = {tmin} is invalid; allowed: tmin >= 0 (lapse time from "
                         "the origin; stretching is about t = 0)")
    if tmax * (1 + max_stretch) > t_last + 1e-9 / fs:
        raise ValueError(f"tmax = {tmax} with max_stretch = {max_stretch} needs the reference "
                         f"up to {tmax * (1 + max_stretch)} but the record ends at {t_last}; "
                         f"allowed: tmax <= {t_last / (1 + max_stretch)}")
    if tmin * (1 - max_stretch) < t0 - 1e-9 / fs:
        raise ValueError(f"tmin = {tmin} with max_stretch = {max_stretch} needs the reference "
                         f"from {tmin * (1 - max_stretch)} but the record starts at {t0}; "
                         f"allowed: tmin >= {t0 / (1 - max_stretch)}")
    i0, i1 = _window_indices(tmin, tmax, t0, fs, n)
    filtered = bool(prefilter) and fmin is not None
    if filtered:
        R = bandpass(R[:1] if single else R, fs, fmin, fmax, corners)
        C = bandpass(C, fs, fmin, fmax, corners)
    elif single:
        R = R[:1]
    tw = t0 + np.arange(i0, i1 + 1) / fs
    eps_grid = np.linspace(-max_stretch, max_stretch, n_stretch)

    # ---- log-time grid (shared by all traces)
    t_lo = max(tmin, tmax / float(log_ratio), tw[0], 1.0 / fs)
    u1, u2 = math.log(t_lo), math.log(tmax)
    # u step: at tmax, one sample interval (/oversample); with a band, coarser down to
    # 1/(4 fmax) (the band stays below the resampled grid's Nyquist frequency)
    rate = fs if fmax is None else min(fs, 4.0 * fmax)
    du = 1.0 / (rate * tmax * float(oversample))
    m_lo = math.floor(math.log(1 - max_stretch) / du) - 2
    m_hi = math.ceil(math.log(1 + max_stretch) / du) + 2
    nj_win = math.floor((u2 - u1) / du) + 1          # u samples inside the window
    L = nj_win + (m_hi - m_lo)                         # u samples of the reference
    u = u1 + (np.arange(L) + m_lo) * du               # u[j] for j in [0, L)
    jw = slice(-m_lo, -m_lo + nj_win)                  # window part of the grid
    xr = (np.exp(u) - t0) * fs                         # fractional sample index
    M = _keys_matrix(np.clip(xr, 0, n - 1), n)
    Mw = M[jw]
    q = np.zeros(L)
    q[jw] = np.exp(u[jw]) * du                         # quadrature weight dt = e^u du
    nfft = sfft.next_fast_len(L)
    Fq = np.conj(sfft.rfft(q, nfft))
    Q = q.sum()
    shifts = np.arange(m_lo, m_hi + 1)
    sidx = np.where(shifts >= 0, shifts, nfft + shifts)
    pos = np.log1p(eps_grid) / du - m_lo             # fractional index into shifts

    # ---- window quantities for the direct (refined) correlation
    Cw = C[:, i0:i1 + 1]
    Cc = Cw - Cw.mean(axis=1, keepdims=True)
    cnorm = np.sqrt((Cc * Cc).sum(axis=1))
    if np.any(cnorm == 0):
        raise ValueError(f"cur row(s) {np.flatnonzero(cnorm == 0)[:10].tolist()} are constant "
                         f"(zero variance) in the window [{tmin}, {tmax}]; drop them")
    Rw0 = R[:, i0:i1 + 1]
    Rc0 = Rw0 - Rw0.mean(axis=1, keepdims=True)
    rnorm0 = np.sqrt((Rc0 * Rc0).sum(axis=1))
    if np.any(rnorm0 == 0):
        raise ValueError(f"ref row(s) {np.flatnonzero(rnorm0 == 0)[:10].tolist()} are constant "
                         f"(zero variance) in the window [{tmin}, {tmax}]; drop them")
    cc0 = (Rc0 * Cc).sum(axis=1) / (rnorm0 * cnorm)

    def ref_terms(Rrows: np.ndarray) -> tuple[np.ndarray, ...]:
        """The reference on the u grid: its spectrum and its windowed sums per shift."""
        Rt = np.zeros((Rrows.shape[0], nfft))           # zero-padded to the FFT length
        Rt[:, :L] = (M @ Rrows.T).T
        Fr = sfft.rfft(Rt, axis=1)
        Sr = sfft.irfft(Fq * Fr, nfft, axis=1)[:, sidx]
        Srr = sfft.irfft(Fq * sfft.rfft(Rt * Rt, axis=1), nfft, axis=1)[:, sidx]
        return Fr, Sr, np.maximum(Srr - Sr * Sr / Q, 1e-300)

    if single:
        shared_terms = ref_terms(R)
        spl_shared = _Spline3(R, shared=True) if refine else None
    # Newton steps are bounded by the u step (in eps): the grid maximum, interpolated
    # between u samples, lies within half a step of the true one
    step_max = max(eps_grid[1] - eps_grid[0], du)
    if fmin is not None:
        fc = np.full(ntr, 0.5 * (fmin + fmax))
        bw = np.full(ntr, fmax - fmin)
    else:
        fc, bw = _spectral_centroid(Rw0, fs)
        fc, bw = np.broadcast_to(fc, (ntr,)).copy(), np.broadcast_to(bw, (ntr,)).copy()
    cc_grid = np.empty((ntr, n_stretch))
    eps = np.empty(ntr)
    cc = np.empty(ntr)
    n_newton = np.zeros(ntr, dtype=np.int64)
    for a in range(0, ntr, chunk):
        b = min(ntr, a + chunk)
        Fr, Sr, var_r = shared_terms if single else ref_terms(R[a:b])
        Ac = np.zeros((b - a, nfft))
        Ct = (Mw @ C[a:b].T).T
        Ac[:, jw] = Ct * q[jw]
        Sc = Ac.sum(axis=1)
        Scc = (Ac[:, jw] * Ct).sum(axis=1)
        Scr = sfft.irfft(np.conj(sfft.rfft(Ac, axis=1)) * Fr, nfft, axis=1)[:, sidx]
        cov = Scr - Sc[:, None] * Sr / Q
        var_c = np.maximum(Scc - Sc * Sc / Q, 1e-300)
        ccs = cov / np.sqrt(var_r * var_c[:, None])
        cg = _keys_gather(ccs, np.broadcast_to(pos, (b - a, n_stretch)))
        cc_grid[a:b] = cg
        k = np.argmax(cg, axis=1)
        e = eps_grid[k]
        c_out = cg[np.arange(b - a), k]
        if refine:
            spl = spl_shared if single else _Spline3(R[a:b])
            # converged once the next correction is below 1 % of the error bar
            tol = 0.01 * weaver_error(np.clip(c_out, 0.05, 1 - 1e-12), tmin, tmax, fc[a:b],
                                      bw[a:b])
            e, c_out, n_newton[a:b] = _newton_refine(spl, Cc[a:b], cnorm[a:b], tw, e, t0, fs,
                                                     step_max, max_stretch, tol)
        cc[a:b] = c_out
        eps[a:b] = e
    kbest = np.argmax(cc_grid, axis=1)
    at_bound = (kbest == 0) | (kbest == n_stretch - 1) | (np.abs(eps) >= max_stretch
                                                        * (1 - 1e-9))
    err = weaver_error(cc, tmin, tmax, fc, bw)
    params = {"method": "stretching", "fs": fs, "tmin": tmin, "tmax": tmax,
              "max_stretch": max_stretch, "n_stretch": n_stretch, "fmin": fmin, "fmax": fmax,
              "t0": t0, "refine": bool(refine), "oversample": float(oversample),
              "log_ratio": float(log_ratio), "filter": filtered,
              "filter_kind": (f"Butterworth band-pass, {int(corners)} corners, zero phase"
                              if filtered else None),
              "min_cc": float(min_cc), "model": "cur(t) = ref(t(1+eps)), dvv = eps",
              "error": "Weaver et al. (2011)"}
    return {"dvv": eps, "error": err, "cc": cc, "cc0": cc0, "at_bound": at_bound,
            "low_cc": cc < float(min_cc), "fc": fc, "bandwidth": bw, "eps_grid": eps_grid,
            "cc_grid": cc_grid, "n_newton": n_newton, "params": params}


def _newton_refine(spl: _Spline3, Cc: np.ndarray, cnorm: np.ndarray, tw: np.ndarray,
                   e: np.ndarray, t0: float, fs: float, step_max: float, bound: float,
                   tol: Any = 1e-9, max_steps: int = 8
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newton iterations to the continuous maximum of the direct correlation.

    Each step is bounded by ``step_max`` (a concave-down guard: where the curvature is
    not negative the step goes uphill by ``step_max``). A row stops once the next
    correction, ``ω d²`` after a step ``d`` (quadratic convergence; ``ω = sqrt(-c''/c)``,
    the correlation's angular frequency in eps), is below ``tol`` (scalar or per row).
    Returns the stretches, the correlation there (from the last step's quadratic model,
    exact to far below the noise once converged) and the steps taken.
    """
    tol = np.broadcast_to(np.asarray(tol, float), e.shape)
    e = e.copy()
    cc = np.empty(len(e))
    steps = np.zeros(len(e), dtype=np.int64)
    act = np.arange(len(e))
    for _ in range(max_steps):
        c0, c1, c2 = _direct_cc(spl, Cc[act], cnorm[act], tw, e[act], t0, fs, deriv=2,
                                rows=act)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(c2 < 0, -c1 / c2, np.sign(c1) * step_max)
        d = np.clip(d, -step_max, step_max)
        new = np.clip(e[act] + d, -bound, bound)
        d = new - e[act]
        e[act] = new
        cc[act] = c0 + c1 * d + 0.5 * c2 * d * d
        steps[act] += 1
        with np.errstate(invalid="ignore", divide="ignore"):
            omega = np.sqrt(np.where(c2 < 0, -c2 / np.abs(c0), np.inf))
            done = (np.abs(d) < 1e-14) | (omega * d * d < tol[act])
        act = act[~done]
        if act.size == 0:
            break
    return e, cc, steps


def _direct_cc(spl: _Spline3, Cc: np.ndarray, cnorm: np.ndarray, tw: np.ndarray,
               eps: np.ndarray, t0: float, fs: float, deriv: int = 0,
               rows: np.ndarray | None = None) -> list[np.ndarray]:
    """Pearson correlation of centred current windows with ref(t(1+eps)), eps (n,),
    and its first and second derivatives with respect to eps when ``deriv = 2``;
    ``rows`` picks the interpolants of ``spl`` (default: one per row, in order).

    Written with sums only: ``Cc`` is centred, so the stretched reference needs no
    centring in its products with it, and its own variance and derivatives follow from
    its sums (fewer passes over the samples than centring each term)."""
    x = ((tw[None, :] * (1 + eps[:, None])) - t0) * fs
    vals = spl(x, deriv=deriv, rows=rows)
    m = tw.size

    def dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", u, v)

    v0 = vals[0]
    s0 = v0.sum(axis=1)
    N = dot(v0, Cc)
    E = dot(v0, v0) - s0 * s0 / m
    cc = N / (np.sqrt(E) * cnorm)
    if deriv == 0:
        return [cc]
    tws = tw * fs                                      # d x / d eps
    w1 = vals[1] * tws                                 # d r / d eps
    w2 = vals[2] * (tws * tws)                         # d² r / d eps²
    s1, s2 = w1.sum(axis=1), w2.sum(axis=1)
    N1, N2 = dot(w1, Cc), dot(w2, Cc)
    E1 = 2 * (dot(v0, w1) - s0 * s1 / m)
    E2 = 2 * (dot(w1, w1) - s1 * s1 / m + dot(v0, w2) - s0 * s2 / m)
    g = E ** -0.5
    g1 = -0.5 * E ** -1.5 * E1
    g2 = 0.75 * E ** -2.5 * E1 * E1 - 0.5 * E ** -1.5 * E2
    return [cc, (N1 * g + N * g1) / cnorm, (N2 * g + 2 * N1 * g1 + N * g2) / cnorm]


def stretching(ref: Any, cur: Any, fs: float, tmin: float | None = None,
               tmax: float | None = None, max_stretch: float = 0.05, n_stretch: int = 1001,
               fmin: float | None = None, fmax: float | None = None, t0: float = 0.0,
               allow_low_cc: bool = False, **kwargs: Any) -> DvvResult:
    """Stretching on one pair of traces; see :func:`stretching_batch` for the parameters.

    ``allow_low_cc``: return a result whose cc after stretching is below ``min_cc``
    (default :data:`LOW_CC`) instead of raising ValueError.

    Returns
    -------
    DvvResult
        ``dvv = eps`` (``cur(t) = ref(t(1+eps))``), ``error`` (Weaver et al. 2011),
        ``cc`` after stretching, ``at_bound``; details ``eps_grid``, ``cc_grid``, ``cc0``,
        ``fc``, ``bandwidth``, ``at_bound``, ``n_newton``. Warns when the maximum is on
        the search bound.
    """
    if np.ndim(ref) != 1 or np.ndim(cur) != 1:
        raise ValueError("stretching: ref and cur must be 1-D (use stretching_batch for 2-D)")
    out = stretching_batch(ref, cur, fs, tmin, tmax, max_stretch, n_stretch, fmin, fmax, t0,
                           **kwargs)
    if out["low_cc"][0] and not allow_low_cc:
        bound = " (on the search bound: the change may exceed it)" if out["at_bound"][0] \
            else ""
        raise ValueError(f"stretching: cc = {float(out['cc'][0]):.3f} after stretching by "
                         f"{float(out['dvv'][0]):+.5f}{bound} is below min_cc = "
                         f"{out['params']['min_cc']:g}: the records do not match (noise, "
                         "another medium, or a change beyond max_stretch = "
                         f"{max_stretch:g}); widen max_stretch, check the band, or accept "
                         "it with allow_low_cc=True (--allow-low-cc)")
    if out["at_bound"][0]:
        warnings.warn(f"stretching: correlation maximum on the search bound ±{max_stretch}; "
                      "increase max_stretch", RuntimeWarning, stacklevel=2)
    return DvvResult(
        dvv=float(out["dvv"][0]), error=float(out["error"][0]), method="stretching",
        cc=float(out["cc"][0]), params=out["params"], at_bound=bool(out["at_bound"][0]),
        details={"eps_grid": out["eps_grid"], "cc_grid": out["cc_grid"][0],
                 "cc0": float(out["cc0"][0]), "fc": float(out["fc"][0]),
                 "bandwidth": float(out["bandwidth"][0]), "at_bound": bool(out["at_bound"][0]),
                 "n_newton": int(out["n_newton"][0])})


# ----------------------------------------------------------------------------- MWCS


def dt_over_t_to_dvv(a: Any) -> np.ndarray:
    """dv/v from the slope a = dt/t of MWCS (midpoint lapse-time convention): -2a/(2+a)."""
    a = np.asarray(a, float)
    return -2 * a / (2 + a)


def _wls_origin(x: np.ndarray, y: np.ndarray, w: np.ndarray, axis: int = -1
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least squares through the origin, y = m x, weights w = 1/σ² (any scale).

    Returns slope, Σ w r² and Σ w x² (the caller turns them into an error).
    """
    swx2 = (w * x * x).sum(axis=axis)
    m = (w * x * y).sum(axis=axis) / swx2
    r = y - np.expand_dims(m, axis) * x
    return m, (w * r * r).sum(axis=axis), swx2


def _hann_kernel(h: int) -> np.ndarray:
    k = np.hanning(2 * h + 3)[1:-1]                  # 2h+1 strictly positive taps
    return k / k.sum()


def _mwcs_windows(R: np.ndarray, C: np.ndarray, starts: np.ndarray, nw: int, fs: float,
                  fmin: float, fmax: float, smoothing: int, taper: float, pad: int,
                  search: float, times: np.ndarray, track: bool = True,
                  min_coherence: float = 0.5, intercept: bool = False,
                  shift: np.ndarray | None = None, a_centre: np.ndarray | None = None
                  ) -> tuple[np.ndarray, ...]:
    """δt, its error, the mean coherence and the lapse-time offset (samples) of every
    window of every trace.

    ``shift`` (n, K) moves each current window by that many samples (the delay is then
    measured about ``shift/fs``, the returned δt is the residual) and ``a_centre`` (n,)
    centres the tracking line's slope search (both from a global guide)."""
    nfft = sfft.next_fast_len(pad * nw)
    f = np.arange(nfft // 2 + 1) * fs / nfft
    band = np.nonzero((f >= fmin - 1e-12 * fs) & (f <= fmax + 1e-12 * fs))[0]
    if band.size < 3:
        raise ValueError(f"band [{fmin}, {fmax}] holds {band.size} frequency bins of the "
                         f"{nw}-sample window (bin {fs / nfft}); allowed: >= 3 (widen the band "
                         "or lengthen the window)")
    h = int(smoothing)
    lo, hi = max(0, band[0] - h), min(len(f) - 1, band[-1] + h)
    sub = band - lo
    tap = scipy.signal.windows.tukey(nw, taper)
    xc = np.arange(nw) - (nw - 1) / 2
    # segments (ntr, K, nw): linear detrend then taper
    idx = starts[:, None] + np.arange(nw)[None, :]
    dtap = np.gradient(tap) * fs                      # taper derivative (1/time unit)
    fsub = f[lo:hi + 1]
    out = []
    fre = []
    g = np.zeros(R.shape[:1] + (idx.shape[0], nw - 1))
    buf = np.zeros(R.shape[:1] + idx.shape[:1] + (nfft,))   # zero-padded once (faster
    basis = np.stack([np.full(nw, 1.0 / nw), xc / (xc * xc).sum()], axis=1)
    for X in (R, C):                                          # than rfft(n=nfft) padding)
        if X is C and shift is not None:
            S = X[np.arange(X.shape[0])[:, None, None], idx[None] + shift[:, :, None]]
        else:
            S = X[:, idx]
        cf = np.einsum("ijk,kl->ijl", S, basis, optimize=False)   # mean and slope
        S -= cf[:, :, :1] + cf[:, :, 1:] * xc
        np.multiply(S, tap, out=buf[:, :, :nw])
        F = sfft.rfft(buf, axis=2)[:, :, lo:hi + 1]
        np.multiply(S, dtap, out=buf[:, :, :nw])
        Fd = sfft.rfft(buf, axis=2)[:, :, lo:hi + 1]
        out.append(F)
        # reassigned frequency (Auger & Flandrin 1995): the taper smears the spectrum, so
        # the phase of bin f carries the delay at f̂ = f - Im(F_w' F_w*)/(2π|F_w|²), not
        # at f; fitting against f biases |δt| low by 1-2 % (a pure shift shows it).
        # Kept power-weighted (numerator here, smoothed below): stable at nulls.
        fre.append(fsub * (F.real ** 2 + F.imag ** 2)
                   - (Fd.imag * F.real - Fd.real * F.imag) / (2 * np.pi))
        g += np.diff(S, axis=2) ** 2                          # s'² at half samples
    Fr, Fc = out
    # lapse time the window's delay refers to: centroid of the tapered derivative energy
    # (a delay estimate weights local delays by w² s'²); the geometric centre is biased
    # when the coda decays inside the window
    g *= (0.5 * (tap[1:] + tap[:-1])) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        toff = (g * (np.arange(nw - 1) + 0.5)).sum(axis=2) / g.sum(axis=2)
    toff = np.where(np.isfinite(toff), toff, (nw - 1) / 2)
    X = Fr * np.conj(Fc)                             # phase = 2π f δt, δt = t_cur - t_ref
    Pr = (Fr * np.conj(Fr)).real
    Pc = (Fc * np.conj(Fc)).real
    if h > 0:
        k = _hann_kernel(h)

        def sm(a: np.ndarray) -> np.ndarray:
            return ndi.convolve1d(a, k, axis=2, mode="reflect")

        # smoothing the cross spectrum also pulls each bin's phase towards the spectral
        # peak: the power-weighted mean of the reassigned frequency over the kernel is
        # the frequency the smoothed phase belongs to
        fre = [sm(a) for a in fre]
        X = sm(X.real) + 1j * sm(X.imag)
        Pr = sm(Pr)
        Pc = sm(Pc)
    # mean of the reference's and the current's (each amplitude-scale invariant)
    with np.errstate(invalid="ignore", divide="ignore"):
        fx = 0.5 * (fre[0] / Pr + fre[1] / Pc)
    fx = np.where(np.isfinite(fx), fx, fsub)[:, :, sub]
    X, Pr, Pc = X[:, :, sub], Pr[:, :, sub], Pc[:, :, sub]
    with np.errstate(invalid="ignore", divide="ignore"):
        coh = np.where(Pr * Pc > 0, np.abs(X) / np.sqrt(Pr * Pc), 0.0)
    coh = np.clip(coh, 0.0, 1.0)
    mcoh = coh.mean(axis=2)
    # inverse phase variance (Clarke et al. 2011 form), capped where coherence -> 1
    c2 = np.minimum(coh, 0.99) ** 2
    w = c2 / (1 - c2)
    w = np.maximum(w, 1e-12)
    omega = 2 * np.pi * fx
    phi = np.angle(X)
    # coarse delay: maximum of the weighted phase-only cross-correlation
    # J(τ) = Re Σ w e^{i(φ - 2π f τ)} over the band bins, on the lags |τ| <= search; it
    # has no free phase, so it is the fit through the origin, and no unwrapping is
    # involved (unwrapping from DC, or even across a noisy band edge, slips cycles)
    dtau = min(1.0 / (8.0 * fmax), search / 4)        # >= 9 lags in a small max_dt
    tau = np.arange(-math.floor(search / dtau), math.floor(search / dtau) + 1) * dtau
    E = np.exp(-2j * np.pi * np.outer(f[band], tau))
    with np.errstate(invalid="ignore", divide="ignore"):
        y = np.where(np.abs(X) > 0, w * X / np.abs(X), 0.0).reshape(-1, band.size)
    # einsum, not matmul: a threaded BLAS on these small products is slower, much
    # slower on a loaded machine
    J = np.einsum("ij,jk->ik", y, E, optimize=False).real.reshape(w.shape[:2] + (tau.size,))
    if track:
        m = _track_cycles(J, tau, times, mcoh, min_coherence,
                          0.5 / (0.5 * (fmin + fmax)), intercept,
                          None if shift is None else shift / fs, a_centre)
    else:
        m = tau[np.argmax(J, axis=2)]
    # refinement: weighted fit through the origin of the phase residual wrapped about
    # the current model, against the reassigned frequencies (weights w = 1/σ² scale)
    def wrapped(m: np.ndarray) -> np.ndarray:
        return np.mod(phi - omega * m[..., None] + np.pi, 2 * np.pi) - np.pi

    for _ in range(3):
        dm, _, _ = _wls_origin(omega, wrapped(m), w)
        m = m + dm
    res = wrapped(m)
    _, ssr, swx2 = _wls_origin(omega, res, w)
    # errors: neighbouring bins are correlated (zero padding, taper, smoothing), so the
    # degrees of freedom are the independent bins in the band
    df_nat = fs / ((tap ** 2).sum() ** 2 / (tap ** 4).sum())
    kk = _hann_kernel(h) if h > 0 else np.ones(1)
    df_smooth = (kk.sum() ** 2 / (kk ** 2).sum()) * fs / nfft
    df_corr = math.hypot(df_nat, df_smooth)
    n_eff = float(np.clip(band.size * (fs / nfft) / df_corr, 2.0, band.size))
    err_res = np.sqrt(ssr / ((n_eff - 1) * swx2))
    # coherence-based: var φ = (1 - c²)/(2 ν c²) = 1/(2 ν w) per bin, ν independent
    # spectral estimates averaged by the smoothing, N/N_eff bins per independent one
    nu = max(1.0, df_smooth / df_nat)
    ce2 = np.minimum(coh, 1 - 1e-9) ** 2             # uncapped here: no error floor
    swx2c = (ce2 / (1 - ce2) * omega * omega).sum(axis=2)
    err_coh = np.sqrt((band.size / n_eff) / (2 * nu * swx2c))
    # the residual estimate has ~N_eff - 1 degrees of freedom (few in a short window:
    # heavy-tailed); the coherence estimate misses model errors; the larger is kept
    err = np.maximum(err_res, err_coh)
    return m, err, mcoh, toff


def dt_regression(t: Any, dt: Any, dt_error: Any, used: Any = None,
                  intercept: bool = False) -> dict:
    """Weighted regression of delays on lapse time: ``dt = a t`` (or ``a t + b``).

    Weights ``1/σ²``. The slope error propagates the given errors and is inflated by
    ``sqrt(χ²/dof)`` when the scatter exceeds them, never deflated: on noise-free data it
    stays the propagated error (``obspy.signal.regression.linear_regression`` returns the
    residual-scaled error, zero on an exact line).

    Parameters
    ----------
    t, dt, dt_error : arrays (..., K)
        Lapse times, delays and their one-sigma errors (rows: independent fits).
    used : bool array (..., K), optional
        Points entering the fit (default all).
    intercept : bool

    Returns
    -------
    dict
        ``slope``, ``intercept`` (0 without), ``slope_error``, ``chi2``, ``n_used``
        (NaN slope and error when fewer than 1, or 2 with intercept, points are used).
    """
    dt = np.asarray(dt, float)
    T = np.broadcast_to(np.asarray(t, float), dt.shape)
    sig = np.broadcast_to(np.asarray(dt_error, float), dt.shape)
    used = np.ones(dt.shape, bool) if used is None else np.broadcast_to(used, dt.shape)
    if np.any(sig[used] <= 0):
        raise ValueError("dt_error must be > 0 for every point used")
    W = np.where(used, 1.0 / np.where(used, sig, 1.0) ** 2, 0.0)
    dtz = np.where(used, dt, 0.0)
    n_used = used.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        if not intercept:
            swt2 = (W * T * T).sum(axis=-1)
            a_ = (W * T * dtz).sum(axis=-1) / swt2
            b_ = np.zeros_like(a_)
            chi2 = (W * (dtz - a_[..., None] * T) ** 2).sum(axis=-1)
            dof = n_used - 1
            ea = 1.0 / np.sqrt(swt2)
        else:
            s0 = W.sum(axis=-1)
            s1 = (W * T).sum(axis=-1)
            s2 = (W * T * T).sum(axis=-1)
            sy = (W * dtz).sum(axis=-1)
            sty = (W * T * dtz).sum(axis=-1)
            det = s0 * s2 - s1 * s1
            a_ = (s0 * sty - s1 * sy) / det
            b_ = (s2 * sy - s1 * sty) / det
            chi2 = (W * (dtz - a_[..., None] * T - b_[..., None]) ** 2).sum(axis=-1)
            dof = n_used - 2
            ea = np.sqrt(s0 / det)
        infl = np.where(dof > 0, np.sqrt(np.maximum(chi2 / np.maximum(dof, 1), 1.0)), 1.0)
        ea = ea * infl
    bad = n_used < (2 if intercept else 1)
    return {"slope": np.where(bad, np.nan, a_), "intercept": np.where(bad, np.nan, b_),
            "slope_error": np.where(bad, np.nan, ea), "chi2": chi2, "n_used": n_used}


def _overlap_inflation(nw: int, starts: np.ndarray, taper: float) -> float:
    """Variance inflation of a regression over overlapping windows.

    The noise of windows k and k+j is correlated by the overlap of their squared tapers,
    ρ_j = Σ w²(t) w²(t + s_j) / Σ w⁴; for slowly varying weights the variance of the slope
    grows by 1 + 2 Σ_j ρ_j (1 for non-overlapping windows).
    """
    if len(starts) < 2:
        return 1.0
    w2 = scipy.signal.windows.tukey(nw, taper) ** 2
    ac = np.correlate(w2, w2, mode="full")[nw - 1:] / (w2 * w2).sum()
    lags = np.diff(starts).mean() * np.arange(1, len(starts))
    lags = lags[lags < nw]
    return 1.0 + 2.0 * float(np.interp(lags, np.arange(nw), ac).sum())


def _track_cycles(J: np.ndarray, tau: np.ndarray, times: np.ndarray,
                  mcoh: np.ndarray, min_coherence: float, half: float,
                  intercept: bool, offset: np.ndarray | None = None,
                  a_centre: np.ndarray | None = None) -> np.ndarray:
    """Coarse delays guided by a global fit: each window's delay is picked within ±half a
    period of ``a0 t (+ b0)``, where ``(a0, b0)`` maximise ``Σ_k J_k(a t_k + b)`` over
    the coherent windows (a grid search; all windows at once, so no window's error
    propagates to the next).

    The per-window maximum of J jumps a cycle once δt nears half a period, and the phase
    fit then looks good (a small error on a wrong delay); the delays of all windows lie on
    one line, which the sum of their correlations finds without ambiguity.

    With shifted current windows, J of window k is about ``offset[:, k]`` (n, K) and the
    slopes searched are ``a_centre ± span/t_max`` (n,); the picks are residuals about
    the offsets.
    """
    n, K, nt = J.shape
    t = np.asarray(times, float)
    dtau = tau[1] - tau[0]
    span = tau[-1]
    tm = np.max(np.abs(t))
    coherent = (mcoh >= min_coherence)[:, :, None]
    Jc = np.where(coherent, J, 0.0)
    a_max = span / tm
    a = np.linspace(-a_max, a_max, 4 * nt + 1)
    bgrid = np.linspace(-span / 2, span / 2, 2 * (nt // 4) + 1) if intercept else np.zeros(1)
    best = np.full(n, -np.inf)
    a0 = np.zeros(n)
    b0 = np.zeros(n)
    rows = np.arange(n)
    kk = np.arange(K)[None, :]
    for bb in bgrid:
        if offset is None:
            pos = ((a[:, None] * t[None, :] + bb) - tau[0]) / dtau      # (na, K)
            ix = (slice(None), kk)
        else:                                                           # (n, na, K)
            ac = a[None, :] + (0.0 if a_centre is None else a_centre[:, None])
            pos = ((ac[:, :, None] * t[None, None, :] + bb - offset[:, None, :])
                   - tau[0]) / dtau
            ix = (rows[:, None, None], kk[None])
        inside = (pos >= 0) & (pos <= nt - 1)
        i = np.clip(np.floor(pos).astype(np.int64), 0, nt - 2)
        fr = np.clip(pos - i, 0.0, 1.0)
        tot = (((1 - fr) * Jc[ix + (i,)] + fr * Jc[ix + (i + 1,)]) * inside).sum(axis=2)
        k = np.argmax(tot, axis=1)
        val = tot[rows, k]
        better = val > best
        best = np.where(better, val, best)
        a_k = a[k] + (0.0 if a_centre is None or offset is None else a_centre)
        a0 = np.where(better, a_k, a0)
        b0 = np.where(better, bb, b0)
    pred = a0[:, None] * t[None, :] + b0[:, None]                       # (n, K)
    if offset is not None:
        pred = pred - offset
    Jm = np.where(np.abs(tau[None, None, :] - pred[:, :, None]) <= half, J, -np.inf)
    return tau[np.argmax(Jm, axis=2)]


MWCS_PERIODS = 3.0
"""Default MWCS window length in periods of ``fmin`` (``window = 3/fmin``, steps of half a
window, as MSNoise practice). Three periods keep about ``12·(fmax-fmin)/fmin`` spectral bins
of the 4× padded window in the band (24 for 0.75-2.25 MHz, where the window is 4 µs) and
a largest shift of a quarter window, 0.75 period of ``fmin``."""


def mwcs_defaults(fmin: float, fmax: float, window: float | None = None,
                  step: float | None = None) -> tuple[float, float]:
    """Window and step of MWCS from the band when not given (any time unit, 1/frequency).

    ``window = MWCS_PERIODS / fmin``, ``step = window / 2``. Raises ValueError when
    ``fmin = 0`` and no window is given (no period to count).
    """
    if window is None:
        if fmin is None or not float(fmin) > 0:
            raise ValueError(f"MWCS window: fmin = {fmin!r} gives no default (the window is "
                             f"{MWCS_PERIODS:g} periods of fmin); give a window or fmin > 0")
        window = MWCS_PERIODS / float(fmin)
    window = _positive("window", window)
    return window, (window / 2 if step is None else _positive("step", step))


def mwcs_batch(ref: Any, cur: Any, fs: float, window: float | None, step: float | None,
               fmin: float, fmax: float, smoothing: int = 5, min_coherence: float = 0.5,
               tmin: float | None = None, tmax: float | None = None, t0: float = 0.0,
               taper: float = 0.85, pad: int = 4, max_dt: float | None = None,
               intercept: bool = False, time_reference: str = "energy", track: bool = True,
               chunk: int = 8, on_max_shift: str = "widen", max_dvv: float = 0.05) -> dict:
    """Moving-window cross-spectrum (doublet) on many trace pairs at once.

    Per window (length ``window``, advanced by ``step``; centres from the actual sample
    indices): linear detrend, Tukey (cosine) taper of fraction ``taper``, zero padding to
    ``pad × window``, cross spectrum ``X = F_ref conj(F_cur)`` and auto spectra smoothed
    by a Hann kernel of ``2·smoothing+1`` bins, coherence ``|X|/sqrt(P_ref P_cur)``,
    weights ``w = c²/(1-c²)`` (inverse phase variance, c capped at 0.99). The delay is the
    maximum of ``Re Σ w e^{i(φ - 2π f δt)}`` over ``|δt| <= max_dt`` (the fit through the
    origin without unwrapping), refined by weighted fits of the phase residual wrapped
    about the model, against the reassigned frequencies of the bins. Its error is the
    larger of the residual estimate (with the independent bins as degrees of freedom)
    and the coherence estimate ``var φ = (1-c²)/(2 ν c²)``.

    Then ``δt(t) = a t`` (or ``a t + b`` with ``intercept``) is fitted with weights
    ``1/σ_δt²`` over the windows whose mean coherence is >= ``min_coherence`` (and
    ``|δt| <= max_dt``); the error of ``a`` propagates the window errors and is inflated
    by ``sqrt(χ²/dof)`` when the scatter exceeds them (never deflated).

    Delays beyond the search. A window cannot measure a delay beyond ``max_dt``: its
    maximum within the search is then a wrong cycle, and the regression can even change
    sign. So a global guide is taken first: the stretch maximising the correlation of the
    whole band-passed records (:func:`stretching_batch`, grid only, ``|eps| <= max_dvv``).
    Where its line ``a t`` brings a window's delay within half a period (of the band
    centre) of ``max_dt``, ``on_max_shift="widen"`` moves those current windows by the
    predicted delay (whole samples) and measures the residual, so any delay is measured
    with the same search; ``"error"`` raises instead. The fitted line is checked the same
    way (a second pass, or an error). The result never silently comes from windows whose
    delay was out of reach.

    Parameters
    ----------
    ref, cur : array (nt,) or (n, nt)
    fs : float
        Sampling rate (1/time unit).
    window, step : float or None
        Window length and step (time unit); None: :func:`mwcs_defaults` (3 periods of
        ``fmin``, half-window steps).
    fmin, fmax : float
        Band of the phase fit (frequency unit = 1/time unit), ``0 <= fmin < fmax <= fs/2``.
    smoothing : int
        Half-width, in bins of the padded spectrum, of the Hann smoothing (0: none;
        then the coherence is identically 1).
    min_coherence : float
        Windows below this mean coherence are left out of the δt(t) regression.
    tmin, tmax : float, optional
        Lapse-time range covered by the windows (default: the whole record).
    t0 : float
        Lapse time of the first sample.
    taper : float
        Tukey taper fraction in [0, 1].
    pad : int
        Zero padding factor (>= 1).
    max_dt : float, optional
        Largest |δt| searched in a window, time unit (default: window/4, beyond which
        the overlap of the two windows' content, hence the coherence, drops); windows
        whose δt is at that bound are left out of the regression.
    intercept : bool
        Fit ``δt = a t + b`` instead of ``a t``.
    time_reference : {"energy", "centre"}
        Lapse time assigned to a window's δt: the centroid of its tapered derivative
        energy (default; unbiased when the coda decays inside the window) or the
        geometric centre (as MSNoise).
    track : bool
        Pick each window's delay within ±half a period (of the band centre) of the line
        ``a0 t (+ b0)`` that maximises the summed correlation of the coherent windows
        (cycle-skip protection for large δt; off: each window's maximum within
        ``max_dt``, and delays out of reach are an error, never widened).
    chunk : int
        Traces processed together (memory bound).
    on_max_shift : {"widen", "error"}
        What a delay out of reach of ``max_dt`` does (see above).
    max_dvv : float
        Largest |dv/v| of the global guide (fraction, in (0, 0.5)); a guide maximum on
        that bound with a correlation >= :data:`LOW_CC` is an error (the change may be
        larger). 0 disables the guide (then only the fitted line is checked).

    Returns
    -------
    dict
        ``dvv``, ``error``, ``dt_over_t`` (a), ``dt_over_t_error``, ``intercept`` (b),
        ``coherence`` (mean over used windows), ``n_used``, ``times`` (K,, window
        centres), ``lapse`` (n × K, the lapse times used in the fit), ``dt``,
        ``dt_error``, ``window_coherence``, ``used`` (n × K), ``shift`` (n × K, the
        current windows' offsets, time unit), ``widened`` (n,), ``guide_dvv`` (n,, NaN
        without a guide), ``params``.
    """
    R, C = _as_pair(ref, cur)
    fs = _positive("fs", fs)
    fmin, fmax = _check_band(fmin, fmax, fs, required=True)
    window, step = mwcs_defaults(fmin, fmax, window, step)
    smoothing = int(smoothing)
    if smoothing < 0:
        raise ValueError(f"smoothing = {smoothing} is invalid; allowed: integer >= 0")
    if not (0 <= min_coherence <= 1):
        raise ValueError(f"min_coherence = {min_coherence} is invalid; allowed: [0, 1]")
    if not (0 <= taper <= 1):
        raise ValueError(f"taper = {taper} is invalid; allowed: [0, 1]")
    if on_max_shift not in ("widen", "error"):
        raise ValueError(f"on_max_shift = {on_max_shift!r} is invalid; allowed: 'widen', "
                         "'error'")
    max_dvv = float(max_dvv)
    if not (0 <= max_dvv < 0.5):
        raise ValueError(f"max_dvv = {max_dvv} is invalid; allowed: 0 <= max_dvv < 0.5")
    pad = int(pad)
    if pad < 1:
        raise ValueError(f"pad = {pad} is invalid; allowed: integer >= 1")
    ntr, n = C.shape
    t0 = float(t0)
    t_last = t0 + (n - 1) / fs
    tmin = t0 if tmin is None else float(tmin)
    tmax = t_last if tmax is None else float(tmax)
    i0, i1 = _window_indices(tmin, tmax, t0, fs, n)
    nw = round(window * fs)
    if nw < 8:
        raise ValueError(f"window = {window:.6g} is {nw} samples at fs = {fs:.6g}; allowed: "
                         f">= 8 samples (window >= {8 / fs:.3g}; check the units of the "
                         "window and the band)")
    search = float(max_dt) if max_dt is not None else window / 4
    if not search > 0:
        raise ValueError(f"max_dt = {max_dt} is invalid; allowed: > 0")
    if nw > i1 - i0 + 1:
        raise ValueError(f"empty window list: window = {window} is longer than [tmin, tmax] = "
                         f"[{tmin}, {tmax}]")
    nk = math.floor(((i1 - nw + 1) - i0) / (step * fs) + 1e-9) + 1
    starts = i0 + np.round(np.arange(nk) * step * fs).astype(np.int64)
    starts = starts[starts + nw - 1 <= i1]
    times = t0 + (starts + (nw - 1) / 2) / fs
    K = len(starts)
    fc = 0.5 * (fmin + fmax)
    # a delay is out of reach once its tracking interval (± half a period) passes max_dt
    reach = max(search - 0.5 / fc, 0.5 * search)
    widen = on_max_shift == "widen" and track
    guide = np.full(ntr, np.nan)
    shift = np.zeros((ntr, K), dtype=np.int64)
    outside = np.zeros((ntr, K), dtype=bool)          # shifted beyond the record's end
    a_c = np.zeros(ntr)
    if max_dvv > 0:
        g = _mwcs_guide(R, C, fs, fmin, fmax, tmin, tmax, t0, t_last, max_dvv)
        if g is not None:
            ok = ~g["low_cc"]
            hit = ok & g["at_bound"]
            if hit.any():
                raise ValueError(f"mwcs: the global stretch of trace(s) "
                                 f"{np.flatnonzero(hit)[:10].tolist()} is at the bound "
                                 f"±max_dvv = {max_dvv} (cc {float(g['cc'][hit][0]):.2f}): "
                                 "the change may be larger; raise max_dvv")
            guide = np.where(ok, g["dvv"], np.nan)
            a_g = np.where(ok, -2 * g["dvv"] / (2 + g["dvv"]), 0.0)
            _reach_check(a_g, times, np.zeros((ntr, K)), reach, search, widen, shift,
                         outside, a_c, fs, starts, nw, n, "the global stretch guide")
    for attempt in range(2):
        out = _mwcs_pass(R, C, fs, fmin, fmax, smoothing, taper, pad, search, times, track,
                         min_coherence, intercept, chunk, starts, nw, t0, time_reference,
                         shift if shift.any() else None, a_c, outside)
        resid = out["dt_over_t"][:, None] * out["lapse"] + out["intercept"][:, None] \
            - shift / fs
        fitted = np.isfinite(out["dt_over_t"])
        if not np.any(fitted[:, None] & ~outside & (np.abs(resid) > reach)):
            break
        if attempt == 1:
            raise ValueError("mwcs: after widening, the fitted delays still pass the largest "
                             f"shift max_dt = {search:.4g} (the fit is not a line through "
                             "the windows' delays); check the band and the records")
        _reach_check(np.where(fitted, out["dt_over_t"], 0.0), times,
                     np.where(fitted, out["intercept"], 0.0)[:, None] - shift / fs, reach,
                     search, widen, shift, outside, a_c, fs, starts, nw, n, "the fitted line")
    a_, ea = out["dt_over_t"], out["dt_over_t_error"]
    dvv = dt_over_t_to_dvv(a_)
    err = ea * 4 / (2 + a_) ** 2                     # |d dvv / d a|
    params = {"method": "mwcs", "fs": fs, "window": window, "step": step, "fmin": fmin,
              "fmax": fmax, "smoothing": smoothing, "min_coherence": float(min_coherence),
              "tmin": tmin, "tmax": tmax, "t0": t0, "taper": float(taper), "pad": pad,
              "max_dt": search, "intercept": bool(intercept), "search": search,
              "track": bool(track), "time_reference": time_reference,
              "window_samples": nw, "on_max_shift": on_max_shift, "max_dvv": max_dvv,
              "model": "dt = t_cur - t_ref = a t (+ b); dvv = -2a/(2+a)"}
    out.update({"dvv": dvv, "error": err, "shift": shift / fs, "widened": shift.any(axis=1),
                "guide_dvv": guide, "params": params})
    return out


def _mwcs_guide(R: np.ndarray, C: np.ndarray, fs: float, fmin: float, fmax: float,
                tmin: float, tmax: float, t0: float, t_last: float,
                max_dvv: float) -> dict | None:
    """Grid stretching of the band-passed records over the MWCS range (None when the
    record is too short for it)."""
    g_tmax = min(tmax, (t_last - 2 / fs) / (1 + max_dvv))
    g_tmin = max(tmin, max(t0, 0.0) / (1 - max_dvv), 0.0)
    # trial spacing: a delay error of at most 1/20 period at fmax at the end of the window
    ng = int(np.clip(math.ceil(2 * max_dvv * g_tmax * fmax / 0.05) + 1, 101, 4001))
    single = R.shape[0] == 1 or (R.strides[0] == 0)
    try:
        return stretching_batch(R[:1] if single else R, C, fs, tmin=g_tmin, tmax=g_tmax,
                                max_stretch=max_dvv, n_stretch=ng, fmin=fmin, fmax=fmax,
                                t0=t0, refine=False)
    except ValueError:
        return None


def _reach_check(a: np.ndarray, times: np.ndarray, b: np.ndarray, reach: float,
                 search: float, widen: bool, shift: np.ndarray, outside: np.ndarray,
                 a_c: np.ndarray, fs: float, starts: np.ndarray, nw: int, n: int,
                 what: str) -> None:
    """Shift (in place) the current windows of the rows whose predicted residual delay
    ``a t + b`` passes ``reach``, or raise when widening is off. Windows whose shifted
    position would leave the record are marked in ``outside`` (left out of the fit)."""
    pred = a[:, None] * times[None, :] + b
    far = (np.abs(pred) > reach) & ~outside
    rows = np.flatnonzero(far.any(axis=1))
    if rows.size == 0:
        return
    r0 = rows[0]
    k0 = int(np.argmax(far[r0]))
    if not widen:
        raise ValueError(f"mwcs: {what} puts the delay of trace {int(r0)} at "
                         f"{float(pred[r0, k0] + shift[r0, k0] / fs):+.4g} at lapse time "
                         f"{float(times[k0]):.4g}, beyond the reach of the largest shift "
                         f"max_dt = {search:.4g} (less half a period); a window there would "
                         "measure a wrong cycle. Raise max_dt (the window >= 4 max_dt) or "
                         "let the windows follow the delay (on_max_shift='widen')")
    total = pred[rows] + shift[rows] / fs
    need = np.rint(total * fs).astype(np.int64)
    # the shifted window must stay inside the record
    s = np.clip(need, -starts[None, :], (n - nw) - starts[None, :])
    shift[rows] = s
    outside[rows] = s != need
    a_c[rows] = a[rows]


def _mwcs_pass(R: np.ndarray, C: np.ndarray, fs: float, fmin: float, fmax: float,
               smoothing: int, taper: float, pad: int, search: float, times: np.ndarray,
               track: bool, min_coherence: float, intercept: bool, chunk: int,
               starts: np.ndarray, nw: int, t0: float, time_reference: str,
               shift: np.ndarray | None, a_c: np.ndarray, outside: np.ndarray) -> dict:
    """One measurement of every window and the δt(t) regression."""
    ntr = C.shape[0]
    K = len(starts)
    dt = np.empty((ntr, K))
    dterr = np.empty((ntr, K))
    wcoh = np.empty((ntr, K))
    toff = np.empty((ntr, K))
    for a in range(0, ntr, chunk):
        b = min(ntr, a + chunk)
        dt[a:b], dterr[a:b], wcoh[a:b], toff[a:b] = _mwcs_windows(
            R[a:b], C[a:b], starts, nw, fs, fmin, fmax, smoothing, taper, pad, search,
            times, track, min_coherence, intercept,
            None if shift is None else shift[a:b], None if shift is None else a_c[a:b])
    used = (wcoh >= min_coherence) & np.isfinite(dt)
    used &= (np.abs(dt) < search * (1 - 1e-9)) & ~outside
    half_shift = 0.0 if shift is None else 0.5 * shift      # midpoint of the two windows
    if time_reference == "energy":
        T = t0 + (starts[None, :] + toff + half_shift) / fs
    elif time_reference == "centre":
        T = np.broadcast_to(times, dt.shape) + half_shift / fs
    else:
        raise ValueError(f"time_reference = {time_reference!r} is invalid; allowed: "
                         "'energy', 'centre'")
    if shift is not None:
        dt = dt + shift / fs
    # floor the errors (noise-free data) so that the weights stay finite
    sig = np.maximum(dterr, 1e-9 / fs)
    if np.any(T[used] <= 0) and not intercept:
        raise ValueError("window centres at lapse time <= 0 cannot enter a regression "
                         "through the origin; set tmin > t0 or intercept=True")
    reg = dt_regression(T, dt, sig, used, intercept)
    a_, b_, ea, n_used = reg["slope"], reg["intercept"], reg["slope_error"], reg["n_used"]
    ea = ea * math.sqrt(_overlap_inflation(nw, starts, taper))
    with np.errstate(invalid="ignore", divide="ignore"):
        coh_used = np.where(n_used > 0, (wcoh * used).sum(axis=1) / np.maximum(n_used, 1),
                            np.nan)
    return {"dt_over_t": a_, "dt_over_t_error": ea, "intercept": b_, "coherence": coh_used,
            "n_used": n_used, "times": times, "lapse": T, "dt": dt, "dt_error": dterr,
            "window_coherence": wcoh, "used": used}


def mwcs(ref: Any, cur: Any, fs: float, window: float | None, step: float | None,
         fmin: float, fmax: float,
         smoothing: int = 5, min_coherence: float = 0.5, tmin: float | None = None,
         tmax: float | None = None, t0: float = 0.0, **kwargs: Any) -> DvvResult:
    """MWCS on one pair of traces; see :func:`mwcs_batch` for the parameters.

    Raises ValueError when no window passes ``min_coherence``.
    """
    if np.ndim(ref) != 1 or np.ndim(cur) != 1:
        raise ValueError("mwcs: ref and cur must be 1-D (use mwcs_batch for 2-D)")
    out = mwcs_batch(ref, cur, fs, window, step, fmin, fmax, smoothing, min_coherence, tmin,
                     tmax, t0, **kwargs)
    if not np.isfinite(out["dvv"][0]):
        raise ValueError(f"mwcs: {int(out['n_used'][0])} of {len(out['times'])} windows pass "
                         f"min_coherence = {min_coherence} (best mean coherence "
                         f"{float(np.max(out['window_coherence'])):.3f}); lower it or check "
                         "the band and the window")
    return DvvResult(
        dvv=float(out["dvv"][0]), error=float(out["error"][0]), method="mwcs",
        coherence=float(out["coherence"][0]), params=out["params"],
        details={"times": out["times"], "lapse": out["lapse"][0], "dt": out["dt"][0],
                 "dt_error": out["dt_error"][0],
                 "window_coherence": out["window_coherence"][0], "used": out["used"][0],
                 "dt_over_t": float(out["dt_over_t"][0]),
                 "dt_over_t_error": float(out["dt_over_t_error"][0]),
                 "intercept": float(out["intercept"][0]), "n_used": int(out["n_used"][0]),
                 "shift": out["shift"][0], "widened": bool(out["widened"][0]),
                 "guide_dvv": float(out["guide_dvv"][0])})


# ----------------------------------------------------------------------------- obspy wrappers

_TIME_KEYS = ("tmin", "tmax", "window", "step", "max_dt")
_FREQ_KEYS = ("fmin", "fmax")


def trace_t0(trace: Any, origin: Any = None) -> float:
    """Lapse time (s) of a Trace's first sample.

    ``stats.cemgran.t0_us`` (written by :mod:`cemgran.traces`) wins; else
    ``starttime - origin`` with ``origin`` a UTCDateTime (default: the epoch, the
    convention of :mod:`cemgran.traces`) when the start lies within a day of it;
    else 0 (the first sample is the origin).
    """
    from obspy import UTCDateTime

    cg = trace.stats.get("cemgran", None)
    if origin is None and cg is not None and "t0_us" in cg:
        return float(cg["t0_us"]) * 1e-6
    o = UTCDateTime(0) if origin is None else UTCDateTime(origin)
    d = (trace.stats.starttime.ns - o.ns) * 1e-9
    if origin is None and abs(d) > 86400:
        return 0.0
    return d


def _common_span(ref_trace: Any, cur_trace: Any, t0r: float, t0c: float, fs: float,
                 trim: bool) -> tuple[slice, slice, dict | None]:
    """Sample ranges of the two traces over their common lapse-time span."""
    nr, nc = ref_trace.stats.npts, cur_trace.stats.npts
    off = (t0c - t0r) * fs                             # cur's first sample, in ref samples
    k = round(off)
    if abs(off - k) > 1e-3:
        raise ValueError(f"the records' samples are not on one time grid: cur starts "
                         f"{off:.4f} ref samples after ref; allowed: a whole number of "
                         "samples (resample one first)")
    if k == 0 and nr == nc:
        return slice(0, nr), slice(0, nc), None
    if not trim:
        raise ValueError(f"different spans: ref {nr} samples, cur {nc} samples starting "
                         f"{k} samples later; allowed: equal spans (or trim=True, the "
                         "default: the common span is used)")
    r0, c0 = max(0, k), max(0, -k)
    n = min(nr - r0, nc - c0)
    if n < 8:
        raise ValueError(f"the records overlap on {max(n, 0)} samples (ref {nr}, cur {nc}, "
                         f"offset {k}); allowed: >= 8")
    info = {"ref": [r0, r0 + n], "cur": [c0, c0 + n], "samples": n,
            "ref_npts": nr, "cur_npts": nc,
            "note": "both records cut to their common lapse-time span (sample ranges "
                    "[first, last+1) of each record)"}
    return slice(r0, r0 + n), slice(c0, c0 + n), info


def _band_from_traces(*trs: Any) -> float | None:
    """The probe frequency (MHz) the traces of a cemgran probe carry, if they agree."""
    fq = set()
    for tr in trs:
        cg = tr.stats.get("cemgran", None)
        f = None if cg is None else cg.get("frequency_MHz", None)
        if f is None or not np.isfinite(float(f)) or float(f) <= 0:
            return None
        fq.add(float(f))
    return fq.pop() if len(fq) == 1 else None


def default_units(*trs: Any) -> str:
    """``"us"`` for cemgran traces (``stats.cemgran.t0_us``: probe files and their exports,
    simulated in µs and MHz), else ``"s"``."""
    def cemgran_trace(tr: Any) -> bool:
        cg = tr.stats.get("cemgran", None)
        return cg is not None and "t0_us" in cg

    return "us" if all(cemgran_trace(tr) for tr in trs) else "s"


_STRETCHING_ONLY = ("max_stretch", "n_stretch", "refine", "oversample", "log_ratio",
                    "prefilter", "corners", "min_cc")
_MWCS_ONLY = ("window", "step", "smoothing", "min_coherence", "taper", "pad", "max_dt",
              "intercept", "time_reference", "track", "on_max_shift", "max_dvv")


def measure_pair(ref_trace: Any, cur_trace: Any, method: str = "stretching",
                 units: str | None = None, origin: Any = None, trim: bool = True,
                 definition: str = "ratio", allow_low_cc: bool = False,
                 **params: Any) -> DvvResult:
    """dv/v between two obspy Traces.

    Parameters
    ----------
    ref_trace, cur_trace : obspy.Trace
        Same sampling rate, samples on one time grid.
    method : {"stretching", "mwcs"}
    units : {"s", "us"}, optional
        Unit of the time parameters (``tmin``, ``tmax``, ``window``, ``step``,
        ``max_dt``; frequencies in Hz or MHz accordingly). Default
        :func:`default_units`: µs for cemgran traces (probe files), else s.
    origin : UTCDateTime, optional
        Time of the excitation (lapse time 0); see :func:`trace_t0`.
    trim : bool
        Cut both records to their common lapse-time span (records of different states
        differ in length as the sample thins); reported in ``params["trimmed"]``.
        False: different spans are an error.
    definition : str
        Definition of the returned dv/v (:data:`DEFINITIONS`; default cemgran's exact
        velocity ratio).
    allow_low_cc : bool
        Stretching: accept a cc after stretching below ``min_cc`` (:data:`LOW_CC`).
    **params
        Passed to :func:`stretching` or :func:`mwcs` (None values are dropped; ``tmax = 0``
        means the end of the record, as in ``DvvConfig``); a parameter of the other
        method is refused. MWCS: without ``fmin``/``fmax`` the band of a cemgran probe is
        ``[0.5, 1.5] × its frequency``; without ``window``/``step``,
        :func:`mwcs_defaults` (3 periods of fmin, half-window steps); smoothing 5 bins and
        min_coherence 0.5 as ``DvvConfig``.

    Returns
    -------
    DvvResult
        ``params`` also records both trace ids, their processing history, ``units``,
        ``trimmed`` and the origin of every default (``defaults``).
    """
    if method not in ("stretching", "mwcs"):
        raise ValueError(f"method = {method!r} is invalid; allowed: 'stretching', 'mwcs'")
    if units is None:
        units = default_units(ref_trace, cur_trace)
    if units not in ("s", "us"):
        raise ValueError(f"units = {units!r} is invalid; allowed: 's', 'us'")
    if definition not in DEFINITIONS:
        raise ValueError(f"definition = {definition!r} is invalid; allowed: "
                         + ", ".join(repr(k) for k in DEFINITIONS))
    params = {k: v for k, v in params.items() if v is not None}
    wrong = [k for k in params if k in (_MWCS_ONLY if method == "stretching"
                                        else _STRETCHING_ONLY)]
    if wrong:
        raise ValueError(f"{', '.join(wrong)} do(es) not apply to {method}")
    sr, sc = ref_trace.stats, cur_trace.stats
    if abs(sr.sampling_rate - sc.sampling_rate) > 1e-9 * sr.sampling_rate:
        raise ValueError(f"different sampling rates: ref {sr.sampling_rate} Hz, cur "
                         f"{sc.sampling_rate} Hz; allowed: equal (resample one first)")
    t0r, t0c = trace_t0(ref_trace, origin), trace_t0(cur_trace, origin)
    jr, jc, trimmed = _common_span(ref_trace, cur_trace, t0r, t0c, sr.sampling_rate, trim)
    scale = 1e6 if units == "us" else 1.0
    fs = sr.sampling_rate / scale
    t0 = (t0r + jr.start / sr.sampling_rate) * scale
    ref = np.asarray(ref_trace.data, float)[jr]
    cur = np.asarray(cur_trace.data, float)[jc]
    if params.get("tmax") == 0:                        # DvvConfig: 0 = end of the record
        params.pop("tmax")
    defaults = {}
    if method == "stretching":
        res = stretching(ref, cur, fs, t0=t0, allow_low_cc=allow_low_cc, **params)
        if res.at_bound:
            raise ValueError(f"stretching: the optimum {res.dvv:+.5f} (cc {res.cc:.3f}) is "
                             f"on the search bound ±{res.params['max_stretch']:g}: the change "
                             "may be beyond it; widen max_stretch (--max-stretch)")
    else:
        from .config import DvvConfig

        d = DvvConfig()
        if "fmin" not in params and "fmax" not in params:
            f = _band_from_traces(ref_trace, cur_trace)
            if f is None:
                raise ValueError("MWCS needs a frequency band: give fmin and fmax (--fmin, "
                                 "--fmax) in " + ("MHz" if units == "us" else "Hz"))
            fsc = 1.0 if units == "us" else 1e6          # MHz → the unit system's frequency
            params["fmin"], params["fmax"] = 0.5 * f * fsc, 1.5 * f * fsc
            defaults["band"] = f"[0.5, 1.5] × the probe frequency {f:g} MHz"
        elif "fmin" not in params or "fmax" not in params:
            raise ValueError(f"MWCS band: give both fmin and fmax (got only "
                             f"{'fmin' if 'fmin' in params else 'fmax'})")
        if "window" not in params:
            defaults["window"] = f"{MWCS_PERIODS:g} periods of fmin"
        if "step" not in params:
            defaults["step"] = "half the window"
        params["window"], params["step"] = mwcs_defaults(
            params["fmin"], params["fmax"], params.get("window"), params.get("step"))
        params.setdefault("smoothing", d.mwcs_smoothing)
        params.setdefault("min_coherence", d.mwcs_min_coherence)
        res = mwcs(ref, cur, fs, t0=t0, **params)
    res.params.update({
        "units": {"time": "s" if units == "s" else "us",
                  "frequency": "Hz" if units == "s" else "MHz"},
        "ref_id": ref_trace.id, "cur_id": cur_trace.id,
        "ref_processing": list(sr.get("processing", [])),
        "cur_processing": list(sc.get("processing", [])),
        "trimmed": trimmed, "defaults": defaults,
    })
    return res.converted(definition) if definition != "ratio" else res


# ----------------------------------------------------------------------------- doublet series


def _measure_dt_over_t(ref: np.ndarray, cur: np.ndarray, fs: float, t0: float, method: str,
                       params: dict) -> tuple[float, float, dict]:
    """Relative travel-time change a = dt/t (and its error) between two states.

    2-D inputs (receivers × samples) are measured per receiver and combined by an
    inverse-variance weighted mean whose error is inflated by the scatter.
    """
    if method == "mwcs":
        out = mwcs_batch(ref, cur, fs, t0=t0, **params)
        a, ea = out["dt_over_t"], out["dt_over_t_error"]
        extra = {"coherence": float(np.nanmean(out["coherence"]))}
    elif method == "stretching":
        out = stretching_batch(ref, cur, fs, t0=t0, **params)
        eps, ee = out["dvv"], out["error"]
        a = 1.0 / (1.0 + eps) - 1.0                  # travel times scale by 1/(1+eps)
        ea = ee / (1.0 + eps) ** 2
        extra = {"cc": float(np.mean(out["cc"]))}
    else:
        raise ValueError(f"method = {method!r} is invalid; allowed: 'mwcs', 'stretching'")
    ok = np.isfinite(a) & np.isfinite(ea) & (ea > 0)
    if not ok.any():
        raise ValueError(f"doublet: no receiver gives a finite {method} measurement")
    w = 1.0 / ea[ok] ** 2
    am = float((w * a[ok]).sum() / w.sum())
    e = float(1.0 / math.sqrt(w.sum()))
    if ok.sum() > 1:
        chi2 = float((w * (a[ok] - am) ** 2).sum() / (ok.sum() - 1))
        e *= math.sqrt(max(chi2, 1.0))
    extra["n_receivers"] = int(ok.sum())
    return am, e, extra


def doublet_series(traces_by_state: Sequence[Any] | Mapping[str, Any], strains: Sequence[float],
                   thickness: float | Sequence[float], time_us: Any, method: str = "mwcs",
                   accumulate: str = "quadrature", **params: Any) -> list[dict]:
    """The paper's decomposition δv = δl − δt over consecutive states (Figure 14a/b).

    For each consecutive pair (i−1, i) the relative travel-time change
    ``δt_i = dt/t`` is measured (MWCS slope, or stretching converted to travel time) and
    the relative thickness change ``δl_i = l_i/l_{i−1} − 1``; both are accumulated back to
    state 0 (products of ratios), with the pair errors accumulated in quadrature (or
    linearly, the conservative bound).

    Parameters
    ----------
    traces_by_state : sequence or mapping of arrays (or obspy Trace / Stream)
        One entry per state, in loading order: a trace (nt,) (e.g. the summed trace) or
        receivers × nt (measured per receiver, combined by a weighted mean).
    strains : sequence of float
        Macroscopic strain of each state (fraction).
    thickness : float or sequence of float
        Initial thickness l0 (then ``l_i = l0 (1 − ε_i)``), or each state's thickness, mm.
    time_us : array (nt,)
        Sample times (µs, acoustic lapse time).
    method : {"mwcs", "stretching"}
    accumulate : {"quadrature", "linear"}
    **params
        Passed to :func:`mwcs_batch` / :func:`stretching_batch` (µs, MHz).

    Returns
    -------
    list of dict
        Per state: ``index``, ``state``, ``strain``, ``thickness``, accumulated ``dl``,
        ``dt``, ``dv`` (exact ``(1+dl)/(1+dt) − 1``), ``dv_linear`` (Σ(δl − δt), the
        paper's first-order sum), ``error``; and the pair values ``pair_dl``, ``pair_dt``,
        ``pair_dv``, ``pair_error`` (zero for state 0), plus ``params``.
    """
    if isinstance(traces_by_state, Mapping):
        names = [str(k) for k in traces_by_state]
        data = list(traces_by_state.values())
    else:
        data = list(traces_by_state)
        names = [str(i) for i in range(len(data))]
    ns = len(data)
    if ns < 2:
        raise ValueError(f"doublet_series needs >= 2 states, got {ns}")
    strains = [float(s) for s in strains]
    if len(strains) != ns:
        raise ValueError(f"{len(strains)} strains for {ns} states")
    if np.ndim(thickness) == 0:
        l0 = _positive("thickness", thickness)
        th = [l0 * (1 - s) for s in strains]
    else:
        th = [float(x) for x in thickness]
        if len(th) != ns:
            raise ValueError(f"{len(th)} thicknesses for {ns} states")
    if any(x <= 0 for x in th):
        raise ValueError(f"thickness must be positive, got {th}")
    if accumulate not in ("quadrature", "linear"):
        raise ValueError(f"accumulate = {accumulate!r} is invalid; allowed: 'quadrature', 'linear'")
    t0, dtu = _uniform_step(time_us)
    fs = 1.0 / dtu
    def as_array(d: Any) -> np.ndarray:
        if hasattr(d, "traces") and not hasattr(d, "data"):          # obspy Stream
            return np.vstack([np.asarray(tr.data, float) for tr in d])
        return np.asarray(getattr(d, "data", d), float)                # Trace or array

    arrays = [as_array(d) for d in data]
    if any(a.shape != arrays[0].shape for a in arrays):
        raise ValueError("every state needs the same trace shape, got "
                         + ", ".join(str(a.shape) for a in arrays))
    rows = [{"index": 0, "state": names[0], "strain": strains[0], "thickness": th[0],
             "dl": 0.0, "dt": 0.0, "dv": 0.0, "dv_linear": 0.0, "error": 0.0,
             "pair_dl": 0.0, "pair_dt": 0.0, "pair_dv": 0.0, "pair_error": 0.0}]
    cum_t, cum_lin, var, lin_err = 1.0, 0.0, 0.0, 0.0
    for i in range(1, ns):
        a, ea, extra = _measure_dt_over_t(arrays[i - 1], arrays[i], fs, t0, method, params)
        dl = th[i] / th[i - 1] - 1.0
        cum_t *= 1.0 + a
        cum_lin += dl - a
        var += ea ** 2
        lin_err += ea
        DL = th[i] / th[0] - 1.0
        DT = cum_t - 1.0
        rows.append({"index": i, "state": names[i], "strain": strains[i], "thickness": th[i],
                     "dl": DL, "dt": DT, "dv": (1 + DL) / (1 + DT) - 1.0, "dv_linear": cum_lin,
                     "error": math.sqrt(var) if accumulate == "quadrature" else lin_err,
                     "pair_dl": dl, "pair_dt": a, "pair_dv": (1 + dl) / (1 + a) - 1.0,
                     "pair_error": ea, **extra})
    prm = {"method": method, "accumulate": accumulate, "units": {"time": "us", "frequency": "MHz"},
           **{k: v for k, v in params.items()}}
    for r in rows:
        r["params"] = prm
    return rows


