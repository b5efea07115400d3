"""probe.h5 → obspy: one Trace per receiver, per-bead gathers, the summed trace, export.

Time convention
---------------
obspy keeps seconds. A cemgran Trace keeps **real seconds**: ``sampling_rate`` in Hz is
``1e6 / dt_us`` (25 MHz → 2.5e7 Hz) and ``starttime`` is ``UTCDateTime(0)`` (the epoch,
standing for the excitation, lapse time 0) plus ``time_us[0]·1e-6`` s. ``UTCDateTime``
rounds to 1 ns, so the exact first-sample time is also kept in ``stats.cemgran.t0_us``
(:func:`trace_time_us` uses it). ``stats.cemgran`` carries the receiver position (mm),
its bead, the state, strain, frequency (MHz), direction, polarisation and sample
thickness (mm). The data unit is MPa, tension > 0: σ_nn of a P probe (channel ``SYY`` or
``SXX``), σ_xy of an S probe (channel ``SXY``).

Export
------
* :func:`write_asdf` / :func:`read_asdf`: a real ASDF file (pyasdf), lossless for MHz
  rates (``starttime`` in ns, ``sampling_rate`` in Hz as float64), the run's provenance
  and the cemgran headers as auxiliary data; pyasdf and obspy read it back.
* :func:`read_probe_obspy`: the obspy waveform plug-in (format ``CEMGRAN``), so that
  ``obspy.read("probe.h5")`` gives the receivers and the summed trace.
* :func:`write_mseed_rescaled`, :func:`write_sac_rescaled` / :func:`read_mseed_rescaled`:
  MiniSEED (or SAC, one file per trace) with time
  rescaled by ``time_scale`` (default 1e-6: one file second is one real microsecond, so
  25 MHz is written as 25 Hz and a record starting 2 µs after the origin starts 2 s after
  the epoch), float64 samples, and a JSON sidecar ``<file>.json`` recording the scale and
  the exact rates. MiniSEED stores the rate as a float32 or a pair of 16-bit integers;
  MHz rates written unscaled come back wrong (and SAC rounds the interval to 1 µs).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from obspy import Stream, Trace, UTCDateTime
from obspy.core.util import AttribDict

from .store import atomic_write_text, provenance

__all__ = [
    "OBSPY_FORMAT", "ProbeData", "bead_gathers", "bead_stream", "is_probe_file",
    "probe_to_stream", "read_asdf", "read_asdf_like", "read_asdf_provenance",
    "read_mseed_rescaled", "read_probe", "read_probe_obspy", "read_stream", "source_trace",
    "stream_to_array", "summed_trace", "trace_time_us", "write_asdf", "write_asdf_like",
    "write_mseed_rescaled", "write_sac_rescaled",
]

NETWORK = "CG"
EPOCH = UTCDateTime(0)


@dataclass
class ProbeData:
    """The content of a ``probe.h5``.

    Attributes
    ----------
    traces : (n_receivers, nt) array, MPa
    time_us : (nt,) array, µs (lapse time from the excitation)
    receiver_position : (n_receivers,) array, mm along the wall
    receiver_bead : (n_receivers,) int array, bead index or -1 (no bead at the wall)
    source : (nt,) array, MPa
    attrs : dict
        ``frequency_MHz``, ``direction``, ``state``, ``strain``, ``thickness_mm`` and the
        provenance attributes.
    path : str
    """

    traces: np.ndarray
    time_us: np.ndarray
    receiver_position: np.ndarray
    receiver_bead: np.ndarray
    source: np.ndarray
    attrs: dict = field(default_factory=dict)
    path: str = ""

    @property
    def dt_us(self) -> float:
        """Sample interval, µs."""
        return float((self.time_us[-1] - self.time_us[0]) / (len(self.time_us) - 1))


def _attr(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def read_probe(path: str | Path) -> ProbeData:
    """Read a ``probe.h5`` (layout of the probing stage), checking shapes and the time axis."""
    from .probing import read_probe as read_probe_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run `cemgran probe` first")
    raw = read_probe_file(path)
    missing = [k for k in ("traces", "time", "receiver_position", "receiver_bead", "source")
               if k not in raw]
    if missing:
        raise ValueError(f"{path}: missing dataset(s) {missing}")
    p = ProbeData(traces=np.asarray(raw["traces"], float),
                  time_us=np.asarray(raw["time"], float),
                  receiver_position=np.asarray(raw["receiver_position"], float),
                  receiver_bead=np.asarray(raw["receiver_bead"]).astype(np.int64),
                  source=np.asarray(raw["source"], float),
                  attrs={k: _attr(v) for k, v in raw["attrs"].items()}, path=str(path))
    nr, nt = p.traces.shape if p.traces.ndim == 2 else (None, None)
    if nr is None or p.time_us.shape != (nt,) or p.source.shape != (nt,):
        raise ValueError(f"{path}: traces {p.traces.shape}, time {p.time_us.shape}, source "
                         f"{p.source.shape}: expected (n, nt), (nt,), (nt,)")
    if p.receiver_position.shape != (nr,) or p.receiver_bead.shape != (nr,):
        raise ValueError(f"{path}: {nr} traces but receiver_position "
                         f"{p.receiver_position.shape}, receiver_bead {p.receiver_bead.shape}")
    d = np.diff(p.time_us)
    if nt < 2 or np.any(d <= 0) or np.ptp(d) > 1e-6 * d.mean():
        raise ValueError(f"{path}: time axis is not uniform and increasing")
    if not np.all(np.isfinite(p.traces)):
        raise ValueError(f"{path}: traces contain NaN/inf")
    return p


def _as_probe(probe: ProbeData | str | Path) -> ProbeData:
    return probe if isinstance(probe, ProbeData) else read_probe(probe)


def _channel(direction: str, polarisation: str = "P") -> str:
    if str(polarisation) == "S":
        return "SXY"                                    # σ_xy, whatever the direction
    d = str(direction).upper()[:1] or "Y"
    return f"S{d}{d}"                                   # σ_yy → "SYY"


def _stats(p: ProbeData, station: str, extra: dict) -> dict:
    a = p.attrs
    t0 = float(p.time_us[0])
    cg = AttribDict({"t0_us": t0, "dt_us": p.dt_us, "unit": "MPa",
                     "state": str(a.get("state", "")), "strain": float(a.get("strain", np.nan)),
                     "frequency_MHz": float(a.get("frequency_MHz", np.nan)),
                     "direction": str(a.get("direction", "")),
                     "polarisation": str(a.get("polarisation", "P")),
                     "thickness_mm": float(a.get("thickness_mm", np.nan)),
                     "probe": p.path, **extra})
    return {"network": NETWORK, "station": station, "location": "",
            "channel": _channel(a.get("direction", "y"), a.get("polarisation", "P")),
            "sampling_rate": 1e6 / p.dt_us,
            "starttime": EPOCH + t0 * 1e-6, "cemgran": cg}


def probe_to_stream(probe: ProbeData | str | Path) -> Stream:
    """One obspy Trace per receiver (station ``R0000``…), seconds and Hz (module docstring)."""
    p = _as_probe(probe)
    traces = []
    for i in range(p.traces.shape[0]):
        tr = Trace(data=p.traces[i].copy(), header=_stats(
            p, f"R{i:04d}", {"receiver": i, "receiver_position_mm": float(p.receiver_position[i]),
                             "receiver_bead": int(p.receiver_bead[i])}))
        tr.stats.processing = [f"cemgran.traces.probe_to_stream: receiver {i} of {p.path}"]
        traces.append(tr)
    return Stream(traces)


def source_trace(probe: ProbeData | str | Path) -> Trace:
    """The emitted pulse as a Trace (station ``SRC``)."""
    p = _as_probe(probe)
    tr = Trace(data=p.source.copy(), header=_stats(p, "SRC", {"receiver": -1}))
    tr.stats.processing = [f"cemgran.traces.source_trace: source of {p.path}"]
    return tr


def trace_time_us(trace: Trace) -> np.ndarray:
    """Lapse times of a Trace's samples, µs (exact ``stats.cemgran.t0_us`` when present)."""
    cg = trace.stats.get("cemgran", None)
    if cg is not None and "t0_us" in cg:
        t0 = float(cg["t0_us"])
    else:
        t0 = (trace.stats.starttime.ns - EPOCH.ns) * 1e-3
    return t0 + np.arange(trace.stats.npts) * (1e6 / trace.stats.sampling_rate)


def stream_to_array(stream: Stream) -> tuple[np.ndarray, np.ndarray]:
    """``(data (n, nt), time_us (nt,))`` of a Stream of aligned traces."""
    if len(stream) == 0:
        raise ValueError("empty stream")
    tr0 = stream[0]
    for tr in stream:
        if (tr.stats.npts != tr0.stats.npts
                or abs(tr.stats.sampling_rate - tr0.stats.sampling_rate)
                > 1e-9 * tr0.stats.sampling_rate
                or abs(tr.stats.starttime.ns - tr0.stats.starttime.ns) > 1):
            raise ValueError(f"trace {tr.id} is not aligned with {tr0.id} (npts, rate or start)")
    return np.vstack([np.asarray(tr.data, float) for tr in stream]), trace_time_us(tr0)


def summed_trace(data: ProbeData | Stream | str | Path, mean: bool = False) -> Trace:
    """The sum of all receiver traces (Figure 10b: the large transducer), as a Trace.

    Receivers where the wall meets no bead carry zero and do not change the sum.
    ``mean=True`` divides by the number of receivers.
    """
    if isinstance(data, Stream):
        X, _ = stream_to_array(data)
        tr = data[0].copy()
        n = len(data)
    else:
        p = _as_probe(data)
        X, n = p.traces, p.traces.shape[0]
        tr = Trace(header=_stats(p, "SUM", {"receiver": -1}))
        tr.stats.processing = [f"cemgran.traces.summed_trace: read {p.path}"]
    tr.data = X.sum(axis=0) / (n if mean else 1)
    tr.stats.station = "SUM"
    cg = tr.stats.get("cemgran", AttribDict())
    for k in ("receiver", "receiver_position_mm", "receiver_bead"):
        cg.pop(k, None)
    cg["n_summed"] = int(n)
    tr.stats.cemgran = cg
    tr.stats.processing = list(tr.stats.get("processing", [])) + [
        f"cemgran.traces.summed_trace: {'mean' if mean else 'sum'} of {n} receivers"]
    return tr


def bead_gathers(probe: ProbeData | str | Path) -> dict[int, dict]:
    """Receivers grouped by the bead they lie on (Figure 10a; voids between beads left out).

    Returns
    -------
    dict
        bead index → ``{"indices", "position_mm", "traces" (k, nt), "mean" (nt,)}``,
        beads in order of position along the wall.
    """
    from .probing import bead_gathers as gather_indices

    p = _as_probe(probe)
    return {b: {"indices": idx, "position_mm": p.receiver_position[idx],
                "traces": p.traces[idx], "mean": p.traces[idx].mean(axis=0)}
            for b, idx in gather_indices(p.receiver_bead).items()}


def bead_stream(probe: ProbeData | str | Path) -> Stream:
    """One Trace per bead of the reception wall: the mean of its receivers (station ``B0000``)."""
    p = _as_probe(probe)
    traces = []
    for b, g in bead_gathers(p).items():
        tr = Trace(data=g["mean"].copy(), header=_stats(
            p, f"B{b:04d}", {"bead": b, "n_receivers": len(g["indices"]),
                             "receiver_position_mm": float(np.mean(g["position_mm"]))}))
        tr.stats.processing = [(f"cemgran.traces.bead_stream: mean of {len(g['indices'])} "
                               f"receivers on bead {b} of {p.path}")]
        traces.append(tr)
    return Stream(traces)


# ----------------------------------------------------------------------------- export


def _cg_json(tr: Trace) -> str:
    cg = tr.stats.get("cemgran", None)
    return json.dumps(dict(cg) if cg is not None else {}, default=float)


ASDF_TAG = "cemgran"
# Auxiliary data of a cemgran ASDF file: the run's provenance and the cemgran headers.
ASDF_PROVENANCE = "CemgranProvenance"
ASDF_HEADERS = "CemgranHeaders"


def _text_data(text: str) -> np.ndarray:
    return np.frombuffer(text.encode(), dtype=np.uint8)


def write_asdf(stream: Stream, path: str | Path, provenance_attrs: dict | None = None
               ) -> Path:
    """Write a Stream as a real ASDF file (pyasdf), atomically; lossless for MHz rates.

    ASDF keeps ``starttime`` in ns (int64) and ``sampling_rate`` in Hz (float64), so the
    real time base is kept. The waveforms carry the tag ``cemgran``; a trace without a
    network gets ``CG``. Auxiliary data:

    * ``CemgranProvenance/config_toml``: the run's ``config.toml`` text (UTF-8 bytes),
      with the other provenance attributes (``cemgran_version``, ``git_revision``...)
      as its parameters;
    * ``CemgranHeaders/traces``: JSON of every trace's id, ``stats.cemgran`` and
      ``processing``, in the stream's order (:func:`read_asdf` restores them).

    Parameters
    ----------
    stream : Stream
        Real-time traces (seconds, Hz).
    path : path-like
    provenance_attrs : dict, optional
        Default :func:`cemgran.store.provenance` of this process.
    """
    import pyasdf

    path = Path(path)
    prov = {k: str(v) for k, v in (provenance_attrs or provenance()).items()}
    st = Stream()
    headers = []
    for tr in stream:
        t = tr.copy()
        t.stats.network = t.stats.network or NETWORK
        t.stats.station = t.stats.station or "NONE"
        t.data = np.asarray(tr.data, np.float64)
        headers.append({"id": t.id, "starttime_ns": t.stats.starttime.ns,
                        "cemgran": json.loads(_cg_json(tr)),
                        "processing": list(tr.stats.get("processing", []))
                        + [f"cemgran.traces.write_asdf: {path.name}"]})
        for k in ("cemgran", "processing", "_format", "mseed", "sac"):
            t.stats.pop(k, None)
        st.append(t)
    keys = {(h["id"], h["starttime_ns"]) for h in headers}
    if len(keys) != len(headers):
        raise ValueError("two traces share an id and a start time; ASDF would keep one")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        with pyasdf.ASDFDataSet(str(tmp), mode="w", compression="gzip-3") as ds:
            ds.add_waveforms(st, tag=ASDF_TAG)
            ds.add_auxiliary_data(data=_text_data(prov.pop("config_toml", "")),
                                  data_type=ASDF_PROVENANCE, path="config_toml",
                                  parameters=prov)
            ds.add_auxiliary_data(data=_text_data(json.dumps(headers, default=float)),
                                  data_type=ASDF_HEADERS, path="traces",
                                  parameters={"format": "JSON list, in the stream's order"})
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_asdf(path: str | Path) -> Stream:
    """Read an ASDF file back into a Stream (pyasdf).

    A file of :func:`write_asdf` gives its traces in the original order with their
    ``stats.cemgran`` and ``processing``; any other ASDF file gives all its waveforms.
    """
    import pyasdf

    with pyasdf.ASDFDataSet(str(path), mode="r") as ds:
        st = Stream()
        for name in ds.waveforms.list():
            sta = ds.waveforms[name]
            for tag in sta.get_waveform_tags():
                st += sta[tag]
        aux = ds.auxiliary_data
        headers = (json.loads(bytes(aux[ASDF_HEADERS]["traces"].data[()]).decode())
                   if ASDF_HEADERS in aux.list() else None)
    if headers is None:
        return st
    by_key = {(tr.id, tr.stats.starttime.ns): tr for tr in st}
    out = Stream()
    for h in headers:
        tr = by_key.get((h["id"], int(h["starttime_ns"])))
        if tr is None:
            raise ValueError(f"{path}: trace {h['id']} of the headers is not in /Waveforms")
        tr.stats.cemgran = AttribDict(h["cemgran"])
        tr.stats.processing = list(h["processing"])
        out.append(tr)
    return out


def read_asdf_provenance(path: str | Path) -> dict[str, str]:
    """The provenance a :func:`write_asdf` file carries: its parameters and ``config_toml``."""
    import pyasdf

    with pyasdf.ASDFDataSet(str(path), mode="r") as ds:
        item = ds.auxiliary_data[ASDF_PROVENANCE]["config_toml"]
        out = {k: _attr(v) for k, v in item.parameters.items()}
        out["config_toml"] = bytes(item.data[()]).decode()
    return out


# The names of the ASDF writer and reader before the files were real ASDF.
write_asdf_like = write_asdf
read_asdf_like = read_asdf


def _rescaled(stream: Stream, time_scale: float, writer: str
              ) -> tuple[list[Trace], list[dict]]:
    """Copies of the traces on the rescaled time base, and what their sidecar records."""
    if not time_scale > 0:
        raise ValueError(f"time_scale = {time_scale!r} is invalid; allowed: > 0")
    out, meta = [], []
    for tr in stream:
        t = tr.copy()
        real_start_ns = tr.stats.starttime.ns
        t.stats.sampling_rate = tr.stats.sampling_rate * time_scale
        t.stats.starttime = UTCDateTime(ns=EPOCH.ns + round((real_start_ns - EPOCH.ns)
                                                             / time_scale))
        t.data = np.asarray(tr.data, np.float64)
        for k in ("cemgran", "processing", "mseed", "sac", "_format"):
            t.stats.pop(k, None)
        out.append(t)
        meta.append({"id": tr.id, "sampling_rate_Hz": tr.stats.sampling_rate,
                     "starttime_ns": real_start_ns, "cemgran": json.loads(_cg_json(tr)),
                     "processing": list(tr.stats.get("processing", []))
                     + [f"cemgran.traces.{writer}: time_scale {time_scale}"]})
    return out, meta


def _write_sidecar(path: Path, time_scale: float, meta: list[dict]) -> None:
    atomic_write_text(path.with_name(path.name + ".json"), json.dumps({
        "time_scale": time_scale,
        "note": ("file time = real time / time_scale from the epoch (the excitation); "
                 "file sampling rate = real rate × time_scale"),
        "traces": meta}, indent=1))


def write_mseed_rescaled(stream: Stream, path: str | Path, time_scale: float = 1e-6) -> Path:
    """Write MiniSEED with time rescaled (module docstring) and a JSON sidecar.

    Parameters
    ----------
    stream : Stream
        Real-time traces (seconds, Hz).
    path : path-like
        MiniSEED file; the sidecar is ``<path>.json``.
    time_scale : float
        Real seconds per file second (1e-6: a file second is a real microsecond).
    """
    path = Path(path)
    out, meta = _rescaled(stream, time_scale, "write_mseed_rescaled")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    Stream(out).write(str(tmp), format="MSEED", encoding="FLOAT64")
    tmp.replace(path)
    _write_sidecar(path, time_scale, meta)
    return path


def write_sac_rescaled(stream: Stream, out_dir: str | Path, time_scale: float = 1e-6
                       ) -> list[Path]:
    """Write one SAC file per trace, ``<out_dir>/<trace id>.sac``, time rescaled as
    :func:`write_mseed_rescaled`, each with its JSON sidecar ``<file>.json``.

    The SAC header says the scale too: ``user0`` = ``time_scale`` (real seconds per file
    second) and ``kuser0 = "TSCALE"``; ``b`` = 0 at the file start time. SAC stores the
    interval ``delta`` as a float32 (1e-7 relative); obspy's reader rounds
    ``stats.delta`` further to 1e-6 file seconds (2e-5 relative at 60 MHz), while
    ``stats.sac.delta`` keeps the header's value and the sidecar the exact real rate.
    """
    out_dir = Path(out_dir)
    traces, meta = _rescaled(stream, time_scale, "write_sac_rescaled")
    ids = [t.id for t in traces]
    if len(set(ids)) != len(ids):
        raise ValueError("two traces share an id; SAC files are named after it")
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for t, m in zip(traces, meta):
        t.stats.sac = AttribDict({"user0": float(time_scale), "kuser0": "TSCALE"})
        path = out_dir / f"{t.id}.sac"
        tmp = path.with_name(f".{path.name}.tmp")
        t.write(str(tmp), format="SAC")
        tmp.replace(path)
        _write_sidecar(path, time_scale, [m])
        paths.append(path)
    return paths


def read_mseed_rescaled(path: str | Path) -> Stream:
    """Read a MiniSEED or SAC file of :func:`write_mseed_rescaled` or
    :func:`write_sac_rescaled` back to real time (using its sidecar).

    Raises ValueError when the file's rate disagrees with the sidecar (beyond float32).
    """
    from obspy import read

    path = Path(path)
    side = path.with_name(path.name + ".json")
    if not side.is_file():
        raise FileNotFoundError(f"{side} is missing: the time scale of {path} is unknown")
    meta = json.loads(side.read_text())
    scale = float(meta["time_scale"])
    st = read(str(path))
    if len(st) != len(meta["traces"]):
        raise ValueError(f"{path}: {len(st)} traces (records merged or split?) but the "
                         f"sidecar lists {len(meta['traces'])}")
    for tr, m in zip(st, meta["traces"]):
        rate = float(m["sampling_rate_Hz"])
        # obspy rounds a SAC interval to 1e-6 file seconds on reading; the header's own
        # float32 is 1e-7 exact.
        sac = tr.stats.get("sac", None)
        file_rate = 1 / float(sac["delta"]) if sac is not None else tr.stats.sampling_rate
        if abs(file_rate / scale - rate) > 1e-6 * rate:
            raise ValueError(f"{tr.id}: file rate {file_rate} × 1/{scale} "
                             f"disagrees with the sidecar's {rate} Hz")
        tr.stats.sampling_rate = rate
        tr.stats.starttime = UTCDateTime(ns=int(m["starttime_ns"]))
        tr.stats.cemgran = AttribDict(m["cemgran"])
        tr.stats.processing = list(m["processing"])
        for k in ("sac", "mseed", "_format"):
            tr.stats.pop(k, None)
        tr.data = np.asarray(tr.data, np.float64)
    return st


def read_stream(path: str | Path, summed: bool = False) -> Stream:
    """Any trace file as a real-time Stream (the ``cemgran dvv REF CUR`` reader).

    * ``probe.h5`` (datasets ``traces``, ``time``…): one Trace per receiver, or the summed
      trace with ``summed=True``;
    * an ASDF file (:func:`read_asdf`);
    * MiniSEED or SAC with a ``<file>.json`` sidecar of :func:`write_mseed_rescaled` or
      :func:`write_sac_rescaled`;
    * anything else obspy reads (its own time base).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if h5py.is_hdf5(path):
        with h5py.File(path, "r") as h:
            kind = "asdf" if "Waveforms" in h else "probe" if "traces" in h else None
        if kind == "probe":
            return Stream([summed_trace(path)]) if summed else probe_to_stream(path)
        if kind == "asdf":
            st = read_asdf(path)
        else:
            raise ValueError(f"{path}: HDF5 without /Waveforms or /traces (not a trace file)")
    elif path.with_name(path.name + ".json").is_file():
        st = read_mseed_rescaled(path)
    else:
        from obspy import read

        st = read(str(path))
    if summed:
        return Stream([summed_trace(st)])
    return st


# ----------------------------------------------------------------------------- obspy plug-in

OBSPY_FORMAT = "CEMGRAN"
"""The format name of :func:`read_probe_obspy` in obspy's waveform plug-in group: with the
entry points ``obspy.plugin.waveform: CEMGRAN = cemgran.traces`` and
``obspy.plugin.waveform.CEMGRAN: isFormat = cemgran.traces:is_probe_file,
readFormat = cemgran.traces:read_probe_obspy`` installed, ``obspy.read("probe.h5")``
returns the Stream of :func:`read_probe_obspy`."""


def is_probe_file(filename: Any) -> bool:
    """Whether ``filename`` (a path or a binary file object) is a cemgran ``probe.h5``
    (obspy's ``isFormat``: never raises)."""
    try:
        if isinstance(filename, (str, Path)) and not h5py.is_hdf5(filename):
            return False
        with h5py.File(filename, "r") as h:
            return all(k in h for k in ("traces", "time", "receiver_position", "source"))
    except Exception:  # noqa: BLE001 - any unreadable input is "not this format"
        return False


def read_probe_obspy(filename: Any, headonly: bool = False, **kwargs: Any) -> Stream:
    """A ``probe.h5`` as obspy reads it (obspy's ``readFormat``).

    One Trace per receiver (station ``R0000``…) then the summed trace (station ``SUM``),
    in real seconds: ``sampling_rate`` the true rate in Hz, ``starttime`` the epoch plus
    the first sample's lapse time, and ``stats.cemgran`` with the state, strain, frequency
    (MHz), direction, thickness (mm), receiver position (mm) and bead (module docstring).
    ``headonly`` gives the same headers (``npts`` included) with empty data. Other
    keywords of ``obspy.read`` are ignored.
    """
    if not isinstance(filename, (str, Path)):
        raise TypeError(f"{OBSPY_FORMAT}: read a probe.h5 from its path, got "
                        f"{type(filename).__name__}")
    st = probe_to_stream(filename)
    st.append(summed_trace(filename))
    if headonly:
        for tr in st:
            n = tr.stats.npts
            tr.data = np.empty(0)
            tr.stats.npts = n
    return st
