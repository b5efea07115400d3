"""cemgran export: MiniSEED and SAC on the rescaled time base, real ASDF, ParaView series."""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET

import h5py
import meshio
import numpy as np
import pyasdf
import pytest
from obspy import UTCDateTime, read

from cemgran import traces
from cemgran.cli import main
from cemgran.config import preset
from cemgran.vtu import read_pvd, state_fields, triangle_areas, vertex_average

pytestmark = pytest.mark.freefem

STATE_FIELDS = ("damage", "eps_p", "sxx", "syy", "sxy", "szz", "mean_stress", "von_mises")


@pytest.fixture(scope="module")
def block_run(tmp_path_factory):
    """A finished block run up to its probes (about 15 s): three states probed at 1.5 MHz,
    with one wave snapshot each."""
    from cemgran.pipeline import run_pipeline

    cfg = preset("block")
    out = tmp_path_factory.mktemp("export") / "run"
    out.mkdir()
    (out / "config.toml").write_text(cfg.to_toml())
    run_pipeline(cfg, out, stages=("pack", "mesh", "load", "probe"))
    return out


def _probe(run, state="e0.0300"):
    return run / "probes" / f"{state}-1.5-y" / "probe.h5"


def test_miniseed_export_opens_in_obspy_on_the_documented_time_base(block_run, tmp_path):
    assert main(["export", str(block_run), "--format", "mseed", "--state", "e0.0300",
                 "--out", str(tmp_path)]) == 0
    path = tmp_path / "mseed" / "e0.0300-1.5-y.mseed"
    p = traces.read_probe(_probe(block_run))
    st = read(str(path))                        # plain obspy, no cemgran
    assert len(st) == p.traces.shape[0]
    # one file second is one real microsecond: the rate in "Hz" is the rate per µs
    assert st[0].stats.sampling_rate == pytest.approx(1 / p.dt_us, rel=1e-6)
    assert st[0].stats.starttime - UTCDateTime(0) == pytest.approx(p.time_us[0], abs=1e-6)
    np.testing.assert_array_equal(st[3].data, p.traces[3])
    side = json.loads(path.with_name(path.name + ".json").read_text())
    assert side["time_scale"] == 1e-6
    assert side["traces"][0]["sampling_rate_Hz"] == pytest.approx(1e6 / p.dt_us, rel=1e-12)
    manifest = json.loads((tmp_path / "mseed" / "export.json").read_text())
    assert "one real microsecond" in manifest["time_base"]
    assert manifest["stress_sign"] == "tension positive"
    back = traces.read_stream(path)             # cemgran puts the real time base back
    assert back[0].stats.sampling_rate == pytest.approx(1e6 / p.dt_us, rel=1e-12)


@pytest.mark.filterwarnings("ignore:Sample spacing read from SAC file")
def test_sac_export_says_its_time_scale_in_the_header(block_run, tmp_path):
    assert main(["export", str(block_run), "--format", "sac", "--receivers", "summed",
                 "--out", str(tmp_path)]) == 0
    files = sorted((tmp_path / "sac").glob("*/*.sac"))
    assert [f.parent.name for f in files] == ["e0.0300-1.5-y", "e0.0600-1.5-y",
                                             "initial-1.5-y"]
    p = traces.read_probe(_probe(block_run))
    tr = read(str(files[0]))[0]
    assert tr.stats.station == "SUM"
    assert tr.stats.sac.user0 == pytest.approx(1e-6) and tr.stats.sac.kuser0.strip() == "TSCALE"
    assert tr.stats.sac.delta == pytest.approx(p.dt_us, rel=1e-6)      # µs as "s", float32
    np.testing.assert_allclose(tr.data, p.traces.sum(axis=0), rtol=1e-6)   # float32 in SAC
    back = traces.read_stream(files[0])
    assert back[0].stats.sampling_rate == pytest.approx(1e6 / p.dt_us, rel=1e-12)


def test_asdf_export_round_trips_through_pyasdf_with_the_provenance(block_run, tmp_path):
    assert main(["export", str(block_run), "--format", "asdf", "--state", "e0.0300",
                 "--out", str(tmp_path)]) == 0
    path = tmp_path / "asdf" / "e0.0300-1.5-y.h5"
    probe = _probe(block_run)
    p = traces.read_probe(probe)
    with h5py.File(probe) as h:
        run_attrs = dict(h.attrs)
    with pyasdf.ASDFDataSet(str(path), mode="r") as ds:
        assert len(ds.waveforms.list()) == p.traces.shape[0]
        st = ds.waveforms["CG.R0007"]["cemgran"]           # an obspy Stream
        aux = ds.auxiliary_data["CemgranProvenance"]["config_toml"]
        config = bytes(aux.data[()]).decode()
        params = dict(aux.parameters)
    assert st[0].stats.sampling_rate == 1e6 / p.dt_us                # real Hz, exact
    assert st[0].stats.starttime.ns == UTCDateTime(0).ns + round(p.time_us[0] * 1e3)
    np.testing.assert_array_equal(st[0].data, p.traces[7])
    assert config == run_attrs["config_toml"] == (block_run / "config.toml").read_text()
    assert params["git_revision"] == run_attrs["git_revision"]
    assert params["cemgran_version"] == run_attrs["cemgran_version"]
    back = traces.read_asdf(path)               # every receiver, in order, headers kept
    ref = traces.probe_to_stream(probe)
    assert [tr.id for tr in back] == [tr.id for tr in ref]
    for a, b in zip(ref, back):
        np.testing.assert_array_equal(a.data, b.data)
        assert b.stats.cemgran.receiver_position_mm == a.stats.cemgran.receiver_position_mm
    assert traces.read_asdf_provenance(path)["config_toml"] == config


def _check_series(pvd, times, cell_fields, point_fields):
    entries = read_pvd(pvd)
    assert [t for t, _ in entries] == pytest.approx(times)
    files = [ds.get("file") for ds in ET.parse(pvd).getroot().iter("DataSet")]
    assert files and not any(f.startswith("/") or ".." in f for f in files)
    for _, f in entries:
        assert b'format="binary"' in f.read_bytes()[:2000]
        m = meshio.read(f)
        assert set(cell_fields) <= set(m.cell_data)
        assert set(point_fields) <= set(m.point_data)
        assert len(m.cell_data[cell_fields[0]][0]) == len(m.cells_dict["triangle"])
        assert len(m.point_data[point_fields[0]]) == len(m.points)
    return entries


def test_vtu_export_is_a_pvd_series_by_strain_that_meshio_reads(block_run, tmp_path):
    assert main(["export", str(block_run), "--format", "vtu", "--out", str(tmp_path)]) == 0
    # the whole series copied elsewhere still opens: its paths are relative to the .pvd
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "vtu", moved)
    shutil.rmtree(tmp_path / "vtu")
    with h5py.File(block_run / "loading.h5") as f:
        strains = sorted(float(g.attrs["strain"]) for g in f["states"].values())
        last = f["states/e0.0600"]
        syy = last["stress"][()].mean(axis=1)[:, 1]
    assert strains == pytest.approx([0.0, 0.03, 0.06])
    entries = _check_series(moved / "states.pvd", strains, ("region", *STATE_FIELDS),
                            STATE_FIELDS)
    m = meshio.read(entries[-1][1])
    np.testing.assert_allclose(m.cell_data["syy"][0], syy, rtol=1e-12)
    assert m.cell_data["syy"][0].max() < 0          # compressed along y, tension positive
    for probe in ("initial-1.5-y", "e0.0300-1.5-y", "e0.0600-1.5-y"):
        with h5py.File(block_run / "probes" / probe / "probe.h5") as h:
            t_us = [float(d.attrs["t_us"]) for d in h["snapshots"].values()]
        _check_series(moved / "snapshots" / f"{probe}.pvd", t_us, ("syy",), ("syy",))


def test_the_run_writes_its_state_series_itself(block_run):
    with h5py.File(block_run / "loading.h5") as f:
        vtu = {n: g.attrs["vtu"] for n, g in f["states"].items()}
    assert vtu["e0.0300"] == "loading/states/e0.0300/state.vtu"      # relative to the run
    _check_series(block_run / "loading" / "states.pvd", [0.0, 0.03, 0.06],
                  ("region", *STATE_FIELDS), STATE_FIELDS)
    _check_series(block_run / "probes" / "initial-1.5-y" / "snapshots.pvd", [2.0], ("syy",),
                  ("syy",))


def test_export_refuses_a_directory_that_is_not_a_run(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["export", str(empty), "--format", "mseed"]) == 2
    assert "is not a cemgran run: no config.toml" in capsys.readouterr().err
    assert list(empty.iterdir()) == []
    missing = tmp_path / "missing"
    assert main(["export", str(missing), "--format", "vtu"]) == 2
    assert not missing.exists()


def test_export_refuses_options_that_do_not_apply(block_run, tmp_path, capsys):
    assert main(["export", str(block_run), "--format", "vtu", "--receivers", "summed",
                 "--out", str(tmp_path)]) == 2
    assert "does not apply to the vtu format" in capsys.readouterr().err
    assert main(["export", str(block_run), "--format", "asdf", "--state", "e0.9",
                 "--out", str(tmp_path)]) == 2
    assert "holds no probe of state 'e0.9'" in capsys.readouterr().err


def test_vertex_values_are_area_weighted_means_of_the_corner_values():
    # two triangles sharing the edge (1, 2): areas 0.5 and 1.0
    v = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 1.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    a = triangle_areas(v, tri)
    np.testing.assert_allclose(a, [0.5, 1.0])
    corners = np.array([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]])
    got = vertex_average(tri, 4, corners, a)
    # vertex 1: corner 1 of triangle 0 (2) and corner 0 of triangle 1 (10)
    np.testing.assert_allclose(got, [1.0, (0.5 * 2 + 1.0 * 10) / 1.5,
                                     (0.5 * 3 + 1.0 * 30) / 1.5, 20.0])
    stress = np.zeros((2, 3, 4))
    stress[..., 0], stress[..., 1], stress[..., 3] = -3.0, -6.0, -3.0   # sxx, syy, szz
    mf = state_fields(v, tri, np.array([1, 2]), corners, 0 * corners, stress)
    np.testing.assert_allclose(mf.cell_data["damage"], [2.0, 20.0])
    np.testing.assert_allclose(mf.cell_data["mean_stress"], -4.0)
    np.testing.assert_allclose(mf.point_data["von_mises"], 3.0)       # √(3/2)|σᴰ|
    with pytest.raises(ValueError, match="damage has shape"):
        state_fields(v, tri, np.array([1, 2]), corners[:1], corners, stress)


def test_a_snapshot_series_names_its_stress_component(tmp_path):
    from cemgran.probing import snapshot_component
    from cemgran.vtu import write_snapshot_series

    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    snaps = [(0.5, np.array([1.0, 3.0])), (1.0, np.array([2.0, 2.0]))]
    assert [snapshot_component(d, p) for d, p in (("y", "P"), ("x", "P"), ("y", "S"))] \
        == ["yy", "xx", "xy"]
    pvd = write_snapshot_series(tmp_path, snaps, xy, tri, np.array([1, 2]), name="s",
                                component="xy")
    (_, first), _ = _check_series(pvd, [0.5, 1.0], ("sxy", "region"), ("sxy",))
    m = meshio.read(first)
    # the shared edge's vertices average the two triangles (equal areas): 2
    assert m.point_data["sxy"][1] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="component = 'zz'"):
        write_snapshot_series(tmp_path, snaps, xy, tri, np.array([1, 2]), component="zz")
    with pytest.raises(ValueError, match="2 triangles"):
        write_snapshot_series(tmp_path, [(0.5, np.ones(3))], xy, tri, np.array([1, 2]))
