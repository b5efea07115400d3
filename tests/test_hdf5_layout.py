"""The HDF5 files of a run: one ``units`` attribute name, one stress sign, dimension scales."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from cemgran.config import preset
from cemgran.store import STRESS_SIGN, macro_stress
from cemgran.vtu import triangle_areas

# Float datasets that are counts or flags (no unit): the solver's counters per load step.
COUNTS = {"curve/nt", "curve/ndof", "curve/iterations", "curve/remeshed", "curve/substeps",
          "curve/body_contacts", "remesh/step", "remesh/balanced", "remesh/undone",
          "remesh/ndof", "remesh/pieces"}


@pytest.fixture(scope="module")
def block_run(tmp_path_factory):
    """A block run up to its probes (about 15 s)."""
    from cemgran.pipeline import run_pipeline

    cfg = preset("block")
    out = tmp_path_factory.mktemp("layout")
    (out / "config.toml").write_text(cfg.to_toml())
    run_pipeline(cfg, out, stages=("pack", "mesh", "load", "probe"))
    return out


def _datasets(path):
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda n, o: out.__setitem__(n, (o.dtype, dict(o.attrs)))
                     if isinstance(o, h5py.Dataset) else None)
    return out


def _files(run):
    return [run / "loading.h5", *sorted((run / "probes").glob("*/probe.h5"))]


@pytest.mark.freefem
def test_every_dataset_with_a_unit_has_a_units_attribute(block_run):
    for path in _files(block_run):
        for name, (dtype, attrs) in _datasets(path).items():
            assert "unit" not in attrs, f"{path.name}:{name} has the attribute 'unit'"
            if dtype.kind == "f" and name not in COUNTS:
                assert "units" in attrs, f"{path.name}:{name} has no 'units'"
    ld = _datasets(block_run / "loading.h5")
    for name, units in (("curve/strain", "1"), ("curve/d_ave", "1"), ("curve/stress", "MPa"),
                        ("curve/area", "mm2"), ("states/e0.0300/stress", "MPa"),
                        ("states/e0.0300/vertices", "mm"), ("states/e0.0300/damage", "1"),
                        ("states/e0.0300/bond_damage", "mm2")):
        assert ld[name][1]["units"] == units, name
    pr = _datasets(block_run / "probes" / "initial-1.5-y" / "probe.h5")
    for name, units in (("traces", "MPa"), ("source", "MPa"), ("time", "us"),
                        ("receiver_position", "mm"), ("snapshots/0", "MPa")):
        assert pr[name][1]["units"] == units, name


@pytest.mark.freefem
def test_stress_is_tension_positive_in_every_file(block_run):
    for path in _files(block_run):
        with h5py.File(path) as f:
            assert f.attrs["stress_sign"] == STRESS_SIGN == "tension positive"
    with h5py.File(block_run / "loading.h5") as f:
        stress, strain = f["curve/stress"][()], f["curve/strain"][()]
        sigma_macro = macro_stress(f)
        g = f["states/e0.0600"]
        syy = g["stress"][()].mean(axis=1)[:, 1]
        area = triangle_areas(g["vertices"][()], g["triangles"][()])
    assert np.all(stress[1:] < 0)                      # compressed: negative
    np.testing.assert_array_equal(sigma_macro, -stress)
    assert np.all(np.diff(sigma_macro) > 0)
    # the curve and the state agree on the sign: the wall's -F/L is the mean of syy
    k = int(np.argmin(np.abs(strain - 0.06)))
    assert np.average(syy, weights=area) == pytest.approx(stress[k], rel=1e-6)
    with h5py.File(block_run / "probes" / "initial-1.5-y" / "probe.h5") as h:
        src, t, f_mhz = h["source"][()], h["time"][()], h.attrs["frequency_MHz"]
    first_lobe = (t > 0) & (t < 0.5 / f_mhz)
    assert src[first_lobe].max() > 0 and src[first_lobe].min() >= 0   # A > 0: tension first


@pytest.mark.freefem
def test_time_series_carry_their_axes_as_dimension_scales(block_run):
    with h5py.File(block_run / "loading.h5") as f:
        c = f["curve"]
        for key in ("stress", "d_ave", "packing_fraction", "n_plastic_bonds"):
            assert c[key].dims[0].label == "strain"
            np.testing.assert_array_equal(c[key].dims[0][0][()], c["strain"][()])
        assert c["iterations"].dims[0].label == "step"
        assert len(c["step"]) == len(c["iterations"]) == len(c["strain"]) - 1
    with h5py.File(block_run / "probes" / "e0.0300-1.5-y" / "probe.h5") as h:
        tr = h["traces"]
        assert [d.label for d in tr.dims] == ["receiver", "time"]
        np.testing.assert_array_equal(tr.dims[1][0][()], h["time"][()])
        assert tr.dims[0][0].shape == (tr.shape[0],)
        assert h["source"].dims[0].label == "time"
        assert h["receiver_position"].dims[0].label == "receiver"


def test_macro_stress_reads_files_of_either_convention(tmp_path):
    for sign, stored in ((None, [0.0, 5.0]), ("compression positive", [0.0, 5.0]),
                         (STRESS_SIGN, [0.0, -5.0])):
        path = tmp_path / f"{sign}.h5"
        with h5py.File(path, "w") as f:
            f["curve/stress"] = stored
            if sign is not None:
                f.attrs["stress_sign"] = sign
        with h5py.File(path) as f:
            np.testing.assert_array_equal(macro_stress(f), [0.0, 5.0])
    with h5py.File(tmp_path / "bad.h5", "w") as f:
        f["curve/stress"] = [1.0]
        f.attrs["stress_sign"] = "upside down"
        with pytest.raises(ValueError, match="stress_sign = 'upside down' is unknown"):
            macro_stress(f)
