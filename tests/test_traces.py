"""probe.h5 → obspy conversion, gathers, summed trace and lossless export."""

from __future__ import annotations

import json
import warnings

import h5py
import numpy as np
import pytest
from obspy import Stream, Trace, UTCDateTime, read

from cemgran import dvv, traces
from cemgran.store import atomic_h5, provenance


def write_probe_fixture(path, traces_mpa, time_us, position_mm, bead, source, **attrs):
    """A probe.h5 in the probing stage's layout, from synthetic arrays."""
    base = {"frequency_MHz": 1.5, "direction": "y", "state": "initial", "strain": 0.0,
            "thickness_mm": 10.0}
    base.update(attrs)
    with atomic_h5(path, provenance(note="test fixture")) as h:
        h["traces"] = np.asarray(traces_mpa, float)
        h["time"] = np.asarray(time_us, float)
        h["receiver_position"] = np.asarray(position_mm, float)
        h["receiver_bead"] = np.asarray(bead, np.int64)
        h["source"] = np.asarray(source, float)
        for k, v in base.items():
            h.attrs[k] = v
    return path


DT = 0.03                                    # µs: 33.33 MHz, not a float32-exact rate
NT = 600


def _coda(t, eps, seed):
    rng = np.random.default_rng(seed)
    f = rng.normal(1.5, 0.3, 120)
    ph = rng.uniform(0, 2 * np.pi, 120)
    ts = t * (1 + eps)
    return (np.exp(-ts / 8) * (1 - np.exp(-(ts / 1.5) ** 2))
            * np.cos(2 * np.pi * f[:, None] * ts + ph[:, None]).sum(0))


@pytest.fixture
def probe(tmp_path):
    t = DT * np.arange(1, NT + 1)             # first sample one step after the excitation
    bead = np.array([3, 3, 3, -1, 0, 0, -1, 7, 7, 7])
    pos = np.linspace(0.5, 29.5, 10)
    X = np.array([_coda(t, 0.0, i) if b >= 0 else 0 * t for i, b in enumerate(bead)])
    src = np.sin(2 * np.pi * 1.5 * t) * (t < 1 / 1.5)
    return write_probe_fixture(tmp_path / "probe.h5", X, t, pos, bead, src, strain=0.0051,
                               state="e0.0051")


def test_probe_to_stream_one_trace_per_receiver_in_real_seconds(probe):
    st = traces.probe_to_stream(probe)
    p = traces.read_probe(probe)
    assert len(st) == 10
    tr = st[4]
    assert tr.stats.sampling_rate == pytest.approx(1e6 / DT, rel=1e-12)
    assert tr.stats.delta == pytest.approx(DT * 1e-6, rel=1e-12)
    assert tr.stats.starttime == UTCDateTime(0) + DT * 1e-6
    np.testing.assert_allclose(traces.trace_time_us(tr), p.time_us, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(tr.data, p.traces[4])
    cg = tr.stats.cemgran
    assert cg.receiver_bead == 0
    assert cg.receiver_position_mm == pytest.approx(p.receiver_position[4])
    assert cg.state == "e0.0051" and cg.strain == 0.0051 and cg.frequency_MHz == 1.5
    assert tr.id == "CG.R0004..SYY"
    assert "probe_to_stream" in tr.stats.processing[0]
    X, t = traces.stream_to_array(st)
    np.testing.assert_array_equal(X, p.traces)
    np.testing.assert_allclose(t, p.time_us, atol=1e-12)
    src = traces.source_trace(probe)
    np.testing.assert_array_equal(src.data, p.source)


def test_an_s_probe_streams_as_sigma_xy(tmp_path):
    t = DT * np.arange(1, NT + 1)
    src = np.sin(2 * np.pi * 1.5 * t) * (t < 1 / 1.5)
    path = write_probe_fixture(tmp_path / "s.h5", np.vstack([src, src]), t, [0.5, 1.5],
                               [0, 1], src, direction="x", polarisation="S")
    st = traces.probe_to_stream(path)
    assert [tr.id for tr in st] == ["CG.R0000..SXY", "CG.R0001..SXY"]
    assert st[0].stats.cemgran.polarisation == "S"
    # a P probe written before polarisations existed streams as the P probe it is
    assert traces.probe_to_stream(write_probe_fixture(
        tmp_path / "p.h5", [src], t, [0.5], [0], src, direction="x"))[0].id == "CG.R0000..SXX"


def test_summed_trace_and_bead_gathers(probe):
    p = traces.read_probe(probe)
    s = traces.summed_trace(probe)
    np.testing.assert_allclose(s.data, p.traces.sum(axis=0), rtol=1e-12)
    s2 = traces.summed_trace(traces.probe_to_stream(probe), mean=True)
    np.testing.assert_allclose(s2.data, p.traces.mean(axis=0), rtol=1e-12)
    assert s2.stats.processing[-1].startswith("cemgran.traces.summed_trace: mean of 10")
    assert s2.stats.cemgran.n_summed == 10 and "receiver_bead" not in s2.stats.cemgran
    g = traces.bead_gathers(probe)
    assert list(g) == [3, 0, 7]                          # ordered along the wall
    np.testing.assert_array_equal(g[0]["indices"], [4, 5])
    np.testing.assert_allclose(g[7]["mean"], p.traces[7:10].mean(axis=0))
    bs = traces.bead_stream(probe)
    assert [tr.stats.station for tr in bs] == ["B0003", "B0000", "B0007"]
    assert bs[1].stats.cemgran.n_receivers == 2


def test_asdf_round_trip_is_exact(probe, tmp_path):
    st = traces.probe_to_stream(probe)
    path = traces.write_asdf(st, tmp_path / "w.h5")
    back = traces.read_asdf(path)
    assert [tr.id for tr in back] == [tr.id for tr in st]
    for a, b in zip(st, back):
        np.testing.assert_array_equal(a.data, b.data)
        assert b.stats.sampling_rate == a.stats.sampling_rate
        assert b.stats.starttime.ns == a.stats.starttime.ns
        assert dict(b.stats.cemgran) == pytest.approx(dict(a.stats.cemgran))
        assert b.stats.processing[:-1] == a.stats.processing
    with h5py.File(path) as h:
        assert h.attrs["file_format"] == b"ASDF"
    assert "git_revision" in traces.read_asdf_provenance(path)


def test_rescaled_miniseed_round_trip_is_exact(probe, tmp_path):
    st = traces.probe_to_stream(probe)
    path = traces.write_mseed_rescaled(st, tmp_path / "w.mseed")
    raw = read(str(path))
    assert raw[0].stats.sampling_rate == pytest.approx(1 / DT, rel=1e-6)   # "Hz" = per µs
    assert len(raw) == len(st)
    back = traces.read_mseed_rescaled(path)
    for a, b in zip(st, back):
        np.testing.assert_array_equal(a.data, b.data)
        assert b.stats.sampling_rate == a.stats.sampling_rate
        assert b.stats.starttime.ns == a.stats.starttime.ns
        np.testing.assert_allclose(traces.trace_time_us(b), traces.trace_time_us(a), atol=1e-12)
    assert back[0].stats.cemgran.receiver_bead == 3
    # why: MiniSEED written unscaled at 33.3 MHz loses the start (µs resolution), splits
    # the record and rounds the rate to float32; SAC rounds the interval to 0 µs
    tr = st[0].copy()
    del tr.stats.cemgran
    tr.write(str(tmp_path / "raw.mseed"), format="MSEED", encoding="FLOAT64")
    plain = read(str(tmp_path / "raw.mseed"))
    assert (len(plain) > 1 or plain[0].stats.starttime.ns != tr.stats.starttime.ns
            or plain[0].stats.sampling_rate != tr.stats.sampling_rate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr.write(str(tmp_path / "raw.sac"), format="SAC")
        sac = read(str(tmp_path / "raw.sac"))
    assert abs(sac[0].stats.delta - tr.stats.delta) > 1e-3 * tr.stats.delta


def test_read_probe_rejects_bad_files(tmp_path):
    t = DT * np.arange(NT)
    t_bad = t.copy()
    t_bad[10] += 0.01
    p = write_probe_fixture(tmp_path / "bad.h5", np.zeros((2, NT)), t_bad, [0, 1], [0, 1], t)
    with pytest.raises(ValueError, match="uniform"):
        traces.read_probe(p)
    p = write_probe_fixture(tmp_path / "bad2.h5", np.zeros((2, NT)), t, [0, 1, 2], [0, 1, 1], t)
    with pytest.raises(ValueError, match="receiver_position"):
        traces.read_probe(p)
    with pytest.raises(FileNotFoundError, match="cemgran probe"):
        traces.read_probe(tmp_path / "none.h5")


def test_measure_pair_on_probe_streams(tmp_path):
    """End to end: two probe files → obspy traces → dv/v in µs/MHz units."""
    t = DT * np.arange(1, 1500)
    eps = 3e-3
    files = []
    for k, e in enumerate((0.0, eps)):
        X = np.array([_coda(t, e, 1)])
        files.append(write_probe_fixture(tmp_path / f"p{k}.h5", X, t, [1.0], [0], 0 * t))
    a, b = (traces.probe_to_stream(f)[0] for f in files)
    r = dvv.measure_pair(a, b, "stretching", units="us", tmin=2, tmax=40, max_stretch=0.02,
                         n_stretch=201)
    assert r.dvv == pytest.approx(eps, abs=1e-5)
    m = dvv.measure_pair(a, b, "mwcs", units="us", window=4, step=1, fmin=0.75, fmax=2.25,
                         tmin=2, tmax=40)
    assert m.dvv == pytest.approx(eps, abs=5e-5)
    assert m.params["ref_id"] == "CG.R0000..SYY" and m.params["t0"] == pytest.approx(DT)
    assert "probe_to_stream" in m.params["cur_processing"][0]
    # a trace shifted by half a sample is rejected (not on the same time grid)
    c = b.copy()
    c.stats.cemgran.t0_us += DT / 2
    with pytest.raises(ValueError, match="not on one time grid"):
        dvv.measure_pair(a, c, "stretching", units="us")


def test_stream_to_array_rejects_misaligned():
    a = Trace(np.zeros(10), header={"sampling_rate": 1e6})
    b = Trace(np.zeros(11), header={"sampling_rate": 1e6})
    with pytest.raises(ValueError, match="aligned"):
        traces.stream_to_array(Stream([a, b]))


def test_doublet_series_on_probe_streams(tmp_path):
    """Three probe files → Streams → δv = δl − δt accumulated (Figure 14 inputs)."""
    t = DT * np.arange(1, 1500)
    strains = [0.0, 0.004, 0.008]
    dv = [0.0, -0.002, -0.006]
    streams = []
    for k, (e, d) in enumerate(zip(strains, dv)):
        s = (1 + d) / (1 - e) - 1                       # time compression of this state
        X = np.array([_coda(t, s, 1), _coda(t, s, 2)])
        f = write_probe_fixture(tmp_path / f"s{k}.h5", X, t, [1.0, 2.0], [0, 1], 0 * t,
                                strain=e, thickness_mm=10.0 * (1 - e))
        streams.append(traces.probe_to_stream(f))
    th = [st[0].stats.cemgran.thickness_mm for st in streams]
    rows = dvv.doublet_series(streams, strains, th, traces.trace_time_us(streams[0][0]),
                              window=4, step=1, fmin=0.75, fmax=2.25, tmin=2, tmax=40)
    for r, d in zip(rows, dv):
        assert r["dv"] == pytest.approx(d, abs=1e-4)
    assert rows[-1]["n_receivers"] == 2


def test_read_stream_dispatches_on_the_file_kind(probe, tmp_path):
    st = traces.probe_to_stream(probe)
    assert len(traces.read_stream(probe)) == 10
    s = traces.read_stream(probe, summed=True)
    assert len(s) == 1 and s[0].stats.station == "SUM"
    a = traces.write_asdf_like(st, tmp_path / "a.h5")
    assert traces.read_stream(a)[4].id == st[4].id
    m = traces.write_mseed_rescaled(st, tmp_path / "m.mseed")
    assert traces.read_stream(m)[0].stats.sampling_rate == st[0].stats.sampling_rate
    Trace(np.zeros(50), header={"sampling_rate": 100.0}).write(str(tmp_path / "x.sac"),
                                                                format="SAC")
    assert traces.read_stream(tmp_path / "x.sac")[0].stats.sampling_rate == 100.0
    with h5py.File(tmp_path / "other.h5", "w") as h:
        h["x"] = [1]
    with pytest.raises(ValueError, match="not a trace file"):
        traces.read_stream(tmp_path / "other.h5")


def _state_files(tmp_path, lengths, eps, dt=DT):
    """Probe files of one receiver whose records thin with the state (fewer samples)."""
    files = []
    for k, (n, e) in enumerate(zip(lengths, eps)):
        t = dt * np.arange(1, n + 1)
        files.append(write_probe_fixture(tmp_path / f"s{k}.h5", np.array([_coda(t, e, 1)]), t,
                                         [1.0], [0], 0 * t, state=f"e{k}", frequency_MHz=1.5))
    return files


def test_records_of_different_lengths_are_trimmed_to_their_common_span(tmp_path):
    """301/299/297 samples (the records of three states): compared over the common span,
    and the cut is reported; the stretch is that of the common part."""
    files = _state_files(tmp_path, (301, 299, 297), (0.0, 1e-3, 2.5e-3), dt=0.04)
    st = [traces.probe_to_stream(f)[0] for f in files]
    r = dvv.measure_pair(st[0], st[2], "stretching", tmin=1.0, max_stretch=0.02,
                         n_stretch=401)
    assert r.params["units"] == {"time": "us", "frequency": "MHz"}      # from the file
    assert r.params["trimmed"]["ref"] == [0, 297] and r.params["trimmed"]["cur"] == [0, 297]
    assert r.params["trimmed"]["ref_npts"] == 301
    assert r.dvv == pytest.approx(2.5e-3, abs=3 * r.error + 1e-6)
    same = dvv.measure_pair(st[0], st[0], "stretching", tmin=1.0, max_stretch=0.02,
                            n_stretch=401)
    assert same.params["trimmed"] is None and same.dvv == pytest.approx(0, abs=1e-9)
    with pytest.raises(ValueError, match="different spans"):
        dvv.measure_pair(st[0], st[1], "stretching", trim=False)


def test_cli_dvv_on_the_projects_own_records(tmp_path, capsys):
    from cemgran.cli import main

    files = [str(f) for f in _state_files(tmp_path, (1501, 1499, 1497), (0.0, 1e-3, 3e-3))]
    # µs and MHz by default (probe files), trimmed, at_bound always in the JSON
    assert main(["dvv", files[0], files[2], "--tmin", "2", "--max-stretch", "0.02",
                 "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["definition"] == "ratio" and d["at_bound"] is False
    assert d["params"]["units"]["time"] == "us" and d["params"]["filter"] is False
    assert d["params"]["trimmed"]["samples"] == 1497
    assert d["dvv"] == pytest.approx(3e-3, abs=3 * d["error"] + 1e-6)
    # MWCS with no option: band from the probe's frequency, window and step from the band
    assert main(["dvv", files[0], files[2], "--method", "mwcs", "--tmin", "2"]) == 0
    out = capsys.readouterr().out
    assert "window 4 us, step 2 us, band 0.75-2.25 MHz, largest shift 1 us" in out
    assert "trimmed to the common span of 1497 samples" in out
    assert "default band: [0.5, 1.5] × the probe frequency 1.5 MHz" in out
    # a band filters (zero phase), and the definition converts exactly
    assert main(["dvv", files[0], files[1], "--tmin", "2", "--fmin", "0.75", "--fmax", "2.25",
                 "--definition", "log", "--json"]) == 0
    d2 = json.loads(capsys.readouterr().out)
    assert d2["definition"] == "log" and d2["params"]["filter"] is True
    assert d2["dvv"] == pytest.approx(np.log1p(1e-3), abs=3 * d2["error"] + 1e-6)
    # options of the other method: one line, exit 2
    assert main(["dvv", files[0], files[1], "--window", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "cemgran dvv: --window applies to --method mwcs only, not stretching"
    assert main(["dvv", files[0], files[1], "--method", "mwcs", "--allow-low-cc"]) == 2
    assert "--allow-low-cc applies to --method stretching only" in capsys.readouterr().err
    assert main(["dvv", files[0], files[1], "--no-trim"]) == 1
    assert "different spans" in capsys.readouterr().err
    # the largest shift is an option; a delay beyond its reach is followed or refused
    assert main(["dvv", files[0], files[2], "--method", "mwcs", "--tmin", "2",
                 "--max-shift", "0.05", "--json"]) == 0
    d3 = json.loads(capsys.readouterr().out)
    assert d3["params"]["max_dt"] == 0.05 and d3["dvv"] == pytest.approx(3e-3, abs=2e-4)
    assert main(["dvv", files[0], files[2], "--method", "mwcs", "--tmin", "2",
                 "--max-shift", "0.05", "--on-max-shift", "error"]) == 1
    assert "beyond the reach of the largest shift max_dt = 0.05" in capsys.readouterr().err


OBSPY_ENTRY_POINTS = """[obspy.plugin.waveform]
CEMGRAN = cemgran.traces

[obspy.plugin.waveform.CEMGRAN]
isFormat = cemgran.traces:is_probe_file
readFormat = cemgran.traces:read_probe_obspy
"""
"""The entry points the package declares for obspy (pyproject.toml)."""

_READ_WITH_OBSPY = """
import json, sys
import numpy as np
from obspy import read
st = read(sys.argv[1])
head = read(sys.argv[1], headonly=True)
print(json.dumps({
    "stations": [tr.stats.station for tr in st],
    "rates": [tr.stats.sampling_rate for tr in st],
    "formats": sorted({tr.stats._format for tr in st}),
    "cemgran": [[tr.stats.cemgran.state, tr.stats.cemgran.frequency_MHz,
                 tr.stats.cemgran.direction] for tr in st],
    "r4": st[4].data.tolist(), "sum": st[-1].data.tolist(),
    "start_ns": st[0].stats.starttime.ns,
    "head": [len(head), int(head[0].data.size), int(head[0].stats.npts)]}))
"""


def test_obspy_read_of_a_probe_file_returns_its_stream(probe, tmp_path):
    """``obspy.read("probe.h5")``: one Trace per receiver then the summed trace, the true
    sampling rate, state, frequency and direction in stats. Through obspy's own plug-in
    discovery: in a fresh interpreter that sees a distribution declaring the package's
    entry points (the installed package itself once it declares them)."""
    import os
    import subprocess
    import sys

    dist = tmp_path / "site" / "cemgran_obspy_plugin-0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: cemgran-obspy-plugin\n"
                                   "Version: 0\n")
    (dist / "entry_points.txt").write_text(OBSPY_ENTRY_POINTS)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(dist.parent)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep)
                              if p]))
    out = subprocess.run([sys.executable, "-c", _READ_WITH_OBSPY, str(probe)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout.strip().splitlines()[-1])
    p = traces.read_probe(probe)
    assert len(d["stations"]) == 11 and d["stations"][-2:] == ["R0009", "SUM"]
    assert d["rates"] == [pytest.approx(1e6 / DT, rel=1e-12)] * 11
    assert d["formats"] == [traces.OBSPY_FORMAT]
    assert all(c == ["e0.0051", 1.5, "y"] for c in d["cemgran"])
    np.testing.assert_array_equal(d["r4"], p.traces[4])
    np.testing.assert_allclose(d["sum"], p.traces.sum(axis=0), rtol=1e-12)
    assert d["start_ns"] == UTCDateTime(0).ns + round(DT * 1e3)
    assert d["head"] == [11, 0, NT]
    assert traces.is_probe_file(probe) and not traces.is_probe_file(__file__)
    import importlib.metadata

    if not any(ep.name == traces.OBSPY_FORMAT for ep in importlib.metadata.entry_points(
            group="obspy.plugin.waveform")):
        with pytest.raises(TypeError, match="Unknown format"):   # the plug-in is what reads it
            read(str(probe))


def test_cli_dvv_on_plain_miniseed_is_in_seconds(tmp_path, capsys):
    """100 Hz MiniSEED records, band 2-8 Hz, nothing else given: seconds and Hz (not a
    cemgran file), a 1.5 s window (3 periods of fmin), -2 % recovered."""
    from cemgran.cli import main

    t = np.arange(0, 60, 0.01)
    rng = np.random.default_rng(5)
    f, ph = rng.normal(5, 1.2, 200), rng.uniform(0, 2 * np.pi, 200)
    for name, e in (("ref", 0.0), ("cur", -0.02)):
        ts = t * (1 + e)
        x = np.cos(2 * np.pi * f[:, None] * ts + ph[:, None]).sum(0) * np.exp(-ts / 30)
        Trace(x, header={"sampling_rate": 100.0, "starttime": UTCDateTime(2024, 1, 1)}).write(
            str(tmp_path / f"{name}.mseed"), format="MSEED", encoding="FLOAT64")
    args = ["dvv", str(tmp_path / "ref.mseed"), str(tmp_path / "cur.mseed"), "--method",
            "mwcs", "--fmin", "2", "--fmax", "8"]
    assert main(args + ["--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["params"]["units"] == {"time": "s", "frequency": "Hz"}
    assert d["params"]["window"] == pytest.approx(1.5) and d["params"]["step"] == 0.75
    assert d["dvv"] == pytest.approx(-0.02, abs=3 * d["error"] + 1e-6)
