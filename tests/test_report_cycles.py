"""The report's unload-reload cycles: the table in summary.json and summary.md, the figures,
and the readers that interpolate along the strain keeping to the monotonic loading."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from cemgran.config import load_config, with_value
from cemgran.cycles import loading_rows
from cemgran.figures.report_figures import fig_cycles
from cemgran.report import run_values, summary

M0, M_UNLOAD = 10_000.0, 8_000.0          # MPa: the loading's and the unloading's slopes


def write_cycled_curve(path):
    """σ = M0·e (e = −ln(1−ε)) up to 1 %, one cycle at 0.6 % unloading along M_UNLOAD and
    reloading the same way, then on; d_ave grows with ε on the loading rows only and has a
    spike on the cycle's rows that an interpolation along the strain would pick up."""
    load1 = np.linspace(0.0, 0.006, 7)
    down = 0.006 - np.linspace(0.0005, 0.003, 6)
    up = down[::-1][1:].tolist() + [0.006]
    load2 = np.linspace(0.007, 0.013, 7)
    strain = np.r_[load1, down, up, load2]
    branch = np.r_[np.zeros(7), np.ones(6), 2 * np.ones(6), np.zeros(7)].astype(int)
    cycle = np.where(branch > 0, 0, -1)
    cycle[6] = 0                           # the row the cycle starts from is the cycle's too
    e = -np.log1p(-strain)
    e_top = -np.log1p(-0.006)
    stress = np.where(branch == 0, M0 * e, M0 * e_top - M_UNLOAD * (e_top - e))
    d_ave = np.where(branch == 0, strain / 10, 0.5)
    with h5py.File(path, "w") as f:
        c = f.create_group("curve")
        c["strain"], c["stress"], c["d_ave"] = strain, stress, d_ave
        c["n_plastic_bonds"] = np.zeros(len(strain), int)
        c["packing_fraction"] = np.full(len(strain), 0.772)
        c["area"] = np.ones(len(strain))
        c["branch"], c["cycle"] = branch, cycle
        f.attrs["completed"] = 1


def test_the_cycle_table_reaches_summary_json_md_and_figures(tmp_path):
    cfg = with_value(load_config("small"), "loading.cycles", (0.006,))
    write_cycled_curve(tmp_path / "loading.h5")
    summ = summary(cfg, tmp_path, {"states": []})
    (row,) = summ["cycles"]
    assert row["strain"] == pytest.approx(0.006)
    assert row["d_static"] == pytest.approx(1 - M_UNLOAD / M0, abs=1e-6)
    json.dumps(summ, default=float)       # summary.json can hold it
    made = fig_cycles(cfg, tmp_path, {"states": []}, tmp_path)
    assert [p.name for p in made] == ["fig_cycles_stress_strain.png", "fig_cycles_damage.png"]
    assert all(p.stat().st_size > 10_000 for p in made)


def test_a_run_without_cycles_has_no_cycle_table():
    cfg = load_config("small")
    assert not cfg.loading.cycles
    assert fig_cycles(cfg, Path("/nonexistent"), {}, None) == []


def test_readers_along_the_strain_keep_the_monotonic_loading(tmp_path):
    write_cycled_curve(tmp_path / "loading.h5")
    with h5py.File(tmp_path / "loading.h5") as f:
        on = loading_rows(f["curve"])
    assert on.sum() == 14 and not on[7:19].any()
    assert loading_rows({"strain": [0.0, 1e-3]}).all()     # no branch column: all loading
    vals = run_values(load_config("small"), tmp_path, {"states": []})
    # d_ave = ε / 10 on the loading rows; the cycle's 0.5 would pull this up
    assert vals["d_ave_at_1.2%"] == pytest.approx(0.0012, rel=1e-9)


def test_the_figures_beyond_the_paper_are_listed_only_for_runs_that_have_their_data(tmp_path):
    from cemgran.figures.report_figures import MAKERS, makers_for

    small = load_config("small")
    assert makers_for(small) == MAKERS
    cycled = makers_for(with_value(small, "loading.cycles", (0.004,)))
    sheared = makers_for(with_value(small, "probe.polarisations", ("P", "S")))
    assert set(cycled) - set(MAKERS) == {"Unload-reload cycles (static against dynamic damage)"}
    assert set(sheared) - set(MAKERS) == {"Shear waves (Vp/Vs, shear damage)"}
    # S probes added by `cemgran probe --polarisation S` to a run of P probes
    run = tmp_path / "run"
    (run / "probes" / "initial-0.15-y-S").mkdir(parents=True)
    assert set(makers_for(small, run)) == set(MAKERS)
    (run / "probes" / "initial-0.15-y-S" / "probe.h5").write_bytes(b"")
    assert "Shear waves (Vp/Vs, shear damage)" in makers_for(small, run)


def test_the_shear_rows_of_the_analysis_reach_the_summary(tmp_path):
    write_cycled_curve(tmp_path / "loading.h5")
    rows = [{"name": "initial", "strain": 0.0, "direction": "y", "frequency_MHz": 0.15,
             "Vs_mps": 1500.0, "Vp_mps": 2700.0, "Vp_over_Vs": 1.8, "dVs_over_Vs": 0.0,
             "d_macro_S": 0.0, "d_macro": 0.0, "d_ave": 0.0}]
    summ = summary(load_config("small"), tmp_path, {"states": [], "shear": rows})
    assert summ["shear"]["rows"][0]["Vp_over_Vs"] == pytest.approx(1.8)
    assert "shear" not in summary(load_config("small"), tmp_path, {"states": []})


def test_the_measure_stage_reads_the_monotonic_loading_of_a_cycled_curve(tmp_path):
    from cemgran.measure import _loading_info, d_ave_at

    write_cycled_curve(tmp_path / "loading.h5")
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        f["curve/iterations"] = np.arange(1, 26)       # a per-step column: no initial row
    info = _loading_info(tmp_path)
    assert len(info["strain"]) == 14 and np.all(np.diff(info["strain"]) > 0)
    assert info["iterations"].tolist() == list(range(1, 7)) + list(range(19, 26))
    assert d_ave_at(info, 0.012) == pytest.approx(0.0012, rel=1e-9)
