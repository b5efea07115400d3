"""Measurement and report stages on a synthetic run directory with known velocities."""

import json
import re

import h5py
import numpy as np
import pytest

from cemgran.config import load_config, state_name
from cemgran.measure import measure_stage
from cemgran.report import PAPER, comparison_rows, report_stage

H = 3.0                       # sample thickness along y, mm
STRAINS = (0.0, 0.004, 0.008)
SPEEDS = (2.7, 2.65, 2.55)    # mm/µs: the medium slows down under damage
D_AVE = (0.0, 0.0005, 0.0015)


def pulse(t, f):
    return np.where((t >= 0) & (t <= 1 / f), np.sin(2 * np.pi * f * t), 0.0)


def coda(t, f, rng_seed):
    """A deterministic decaying coda after the direct arrival, as a function of lapse time."""
    rng = np.random.default_rng(rng_seed)
    freqs = rng.uniform(0.6 * f, 1.4 * f, 40)
    phases = rng.uniform(0, 2 * np.pi, 40)
    out = np.zeros_like(t)
    for fr, ph in zip(freqs, phases):
        out += np.sin(2 * np.pi * fr * t + ph)
    return out * np.exp(-t / 15.0) * (t > 3.0)   # after the direct pulse


def write_probe(path, state, strain, f, direction, speed, n_rec=40, mesh_kind=2):
    dt = 1 / (40 * f)
    t = np.arange(0, 40.0, dt)
    thickness = H * (1 - strain)
    arrival = thickness / speed
    # Travel times of every wave scale by thickness/speed relative to the initial state.
    scale = (thickness / speed) / (H / SPEEDS[0])
    traces = np.empty((n_rec, len(t)))
    for k in range(n_rec):
        traces[k] = 2 * pulse(t - arrival, f) + 0.3 * coda(t / scale, f, k)
    region = np.ones(n_rec, dtype=int)
    region[::10] = 0               # receivers in voids record nothing
    traces[region == 0] = 0
    path.parent.mkdir(parents=True)
    with h5py.File(path, "w") as h:
        h["traces"] = traces
        h["time"] = t
        h["source"] = pulse(t, f)
        h["receiver_position"] = np.linspace(0, 6, n_rec)
        h["receiver_bead"] = np.where(region > 0, 0, -1)
        h["receiver_region"] = region
        h.attrs.update(frequency_MHz=f, direction=direction, state=state, strain=strain,
                       thickness_mm=thickness, fem_wave_mesh_kind=mesh_kind)


@pytest.fixture
def run_dir(tmp_path):
    for strain, speed in zip(STRAINS, SPEEDS):
        name = state_name(strain)
        for f in (0.75, 1.5):
            # the last state as bamg treats a folded state: a uniform re-mesh, not graded
            write_probe(tmp_path / "probes" / f"{name}-{f:g}-y" / "probe.h5", name, strain, f,
                        "y", speed, mesh_kind=1 if strain == STRAINS[-1] else 2)
    with h5py.File(tmp_path / "loading.h5", "w") as h:
        c = h.create_group("curve")
        c["strain"] = np.array(STRAINS)
        c["d_ave"] = np.array(D_AVE)
        c["stress"] = np.array(STRAINS) * 12.6e3
        c["packing_fraction"] = np.array([0.772, 0.774, 0.776])
        c["area"] = np.array([18.0, 17.93, 17.86])
        h.attrs.update(M0_GPa=12.6, strain_first_plastic=0.001, strain_first_damage=0.0013)
        h.create_group("states")      # the snapshots (none in this synthetic run)
    return tmp_path


def test_measure_recovers_velocities_d_macro_and_doublet(run_dir):
    cfg = load_config("small")
    analysis = json.loads(measure_stage(cfg, run_dir).read_text())
    rows = analysis["states"]
    assert [r["name"] for r in rows] == ["initial", "e0.0040", "e0.0080"]
    assert analysis["tof_frequency_MHz"] == 0.75
    for r, c, e in zip(rows, SPEEDS, STRAINS):
        assert r["V_mps"] == pytest.approx(1e3 * c, rel=2e-3)
        assert r["thickness_mm"] == pytest.approx(H * (1 - e))
        assert r["n_receivers"] == 36          # the 4 receivers in voids are left out
    assert [r["wave_mesh"] for r in rows] == ["graded", "graded", "uniform"]
    v0 = rows[0]["V_mps"]
    for r, e in zip(rows, STRAINS):
        # eq. (1): d_macro = 1 - (V/V0)^2 / (1 - eps)
        assert r["d_macro"] == pytest.approx(1 - (r["V_mps"] / v0) ** 2 / (1 - e), abs=1e-12)
    assert rows[2]["d_macro_over_d_ave"] == pytest.approx(rows[2]["d_macro"] / D_AVE[2])
    dbl = analysis["doublet"]
    assert analysis["doublet_frequency_MHz"] == 1.5
    for r, c in zip(dbl, SPEEDS):
        assert r["dv"] == pytest.approx(c / SPEEDS[0] - 1, abs=2e-3)
    assert dbl[-1]["dl"] == pytest.approx(-STRAINS[-1], rel=1e-9)
    # the time of flight of the doublet's own 1.5 MHz pulses, for Figure 14b
    hf = analysis["states_doublet_frequency"]
    assert [r["name"] for r in hf] == ["initial", "e0.0040", "e0.0080"]
    for r, c in zip(hf, SPEEDS):
        assert r["V_mps"] == pytest.approx(1e3 * c, rel=2e-3)
        assert r["dV_over_V"] == pytest.approx(c / SPEEDS[0] - 1, abs=2e-3)


def test_report_writes_summary_table_and_figures(run_dir):
    cfg = load_config("small")
    measure_stage(cfg, run_dir)
    md = report_stage(cfg, run_dir).read_text()
    summ = json.loads((run_dir / "report" / "summary.json").read_text())
    for key in ("M0_GPa", "strain_first_plastic", "strain_first_damage", "states", "doublet"):
        assert key in summ
    assert set(summ["states"][0]) == {"name", "strain", "d_ave", "thickness_mm", "V_mps",
                                      "dV_over_V", "d_macro", "wave_mesh"}
    assert md.count("| graded |") == 2 and md.count("| uniform |") == 1
    assert "bamg refused the graded wave mesh of e0.0080" in md
    assert "| M0, initial P-wave modulus (GPa) | §2.5.1, Fig. 4 | 12.6 | 12.6 | +0.0 % |" in md
    # synthetic coda and arrival scale alike: the doublet equals the time of flight
    ratio = [r for r in summ["comparison"] if r["key"] == "doublet_over_tof_final"][0]["run"]
    assert ratio == pytest.approx(1.0, abs=0.05)
    assert (run_dir / "report" / "fig12_velocity.png").is_file()
    assert (run_dir / "report" / "fig12_velocity.pdf").is_file()  # PNG and PDF
    assert (run_dir / "report" / "fig14_doublet.png").is_file()
    assert (run_dir / "report" / "fig04_stress_strain.png").is_file()
    assert not (run_dir / "figures").exists()        # the report's copy is the only one
    # Figures needing files the synthetic run lacks are listed with their reason.
    assert any("Figure 2" in f["figure"] for f in summ["figures_not_made"])


def test_records_shorter_than_the_moving_window_skip_the_doublet_not_the_run(run_dir):
    # a block has no coda and short records: `cemgran run --preset block` failed here
    cfg = load_config("small")
    from cemgran.config import with_value

    cfg = with_value(cfg, "dvv.mwcs_window_us", 50.0)     # longer than the 40-µs records
    lines = []

    class Rep:
        info = staticmethod(lines.append)

    analysis = json.loads(measure_stage(cfg, run_dir, reporter=Rep).read_text())
    assert analysis["doublet"] == []
    assert "shorter than the MWCS window 50" in analysis["doublet_skipped"]
    assert any("WARNING: doublet at 1.5 MHz skipped" in s for s in lines)
    assert analysis["states"][2]["V_mps"] == pytest.approx(1e3 * SPEEDS[2], rel=2e-3)
    md = report_stage(cfg, run_dir).read_text()
    assert "- Figure 14 (doublet): doublet at 1.5 MHz skipped" in md


def test_a_run_along_x_says_which_rows_are_the_papers_y_experiment(run_dir):
    from cemgran.config import with_value

    measure_stage(load_config("small"), run_dir)
    md_y = report_stage(load_config("small"), run_dir).read_text()
    md_x = report_stage(with_value(load_config("small"), "loading.axis", "x"), run_dir
                        ).read_text()
    assert "compresses along x" not in md_y
    assert "This run compresses along x. The rows from M0 to the doublet" in md_x
    assert md_x.index("compresses along x") < md_x.index("| quantity |")


def test_comparison_rows_relative_difference():
    vals = {p.key: None for p in PAPER}
    vals["M0_GPa"] = 11.34
    rows = {r["key"]: r for r in comparison_rows(vals)}
    assert rows["M0_GPa"]["rel_diff"] == pytest.approx(-0.1)
    assert rows["n_beads"]["run"] is None


def test_measure_without_probes_says_what_to_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="cemgran probe"):
        measure_stage(load_config("small"), tmp_path)


def test_report_says_what_the_loading_eroded(run_dir):
    cfg = load_config("small")
    with h5py.File(run_dir / "loading.h5", "a") as h:
        h["curve/eroded_area"] = np.array([0.0, 3.5e-6])    # the rows of steps 1 and 2
        h.attrs["program_eroded"] = 2
    measure_stage(cfg, run_dir)
    md = report_stage(cfg, run_dir).read_text()
    ls = json.loads((run_dir / "report" / "summary.json").read_text())["loading_status"]
    assert ls["eroded_area_mm2"] == 3.5e-6 and ls["eroded_triangles"] == 2
    assert ls["strain_first_erosion"] == STRAINS[2]
    assert "eroded 2 triangles of crushed cement, 3.5e-06 mm² in all, from ε = 0.800 %" in md


def test_report_of_a_loading_without_erosion_says_nothing_of_it(run_dir):
    cfg = load_config("small")
    measure_stage(cfg, run_dir)
    md = report_stage(cfg, run_dir).read_text()
    ls = json.loads((run_dir / "report" / "summary.json").read_text())["loading_status"]
    assert ls["eroded_area_mm2"] == 0 and ls["strain_first_erosion"] is None
    assert "eroded" not in md


def test_the_elastic_parts_largest_dv_over_v_is_over_the_states_before_the_first_damage(
        run_dir):
    from cemgran.report import run_values

    cfg = load_config("small")

    def largest(strains_dv):
        states = [{"name": state_name(s), "strain": s, "dV_over_V": dv} for s, dv in strains_dv]
        return run_values(cfg, run_dir, {"states": states})["dV_over_V_max"]

    # first damage at 0.13 % (the fixture's loading.h5): the states up to it count, the
    # initial state's 0 and the damaged states' larger values do not
    assert largest([(0.0, 0.0), (0.001, 0.004), (0.0013, 0.006), (0.004, 0.02)]) == 0.006
    # paper-x probes no state there: no value, not the initial state's 0
    assert largest([(0.0, 0.0), (0.004, -0.0036), (0.008, -0.088)]) is None


def test_a_state_on_another_wave_mesh_is_compared_with_the_initial_state_on_it(run_dir):
    # The initial state on the uniform re-mesh, 2 % slower than on the graded one (as on
    # the paper-x sample): the uniform state e0.0080 is compared with it.
    slow = 0.98 * SPEEDS[0]
    for f in (0.75, 1.5):
        write_probe(run_dir / "probes" / f"initial-{f:g}-y-ref-uniform" / "probe.h5",
                    "initial", 0.0, f, "y", slow, mesh_kind=1)
    cfg = load_config("small")
    rows = json.loads(measure_stage(cfg, run_dir).read_text())["states"]
    assert [r["name"] for r in rows] == ["initial", "e0.0040", "e0.0080"]   # not a state
    assert [r["reference_wave_mesh"] for r in rows] == ["graded", "graded", "uniform"]
    assert rows[1]["dV_over_V"] == pytest.approx(SPEEDS[1] / SPEEDS[0] - 1, abs=2e-3)
    assert rows[2]["V0_mps"] == pytest.approx(1e3 * slow, rel=2e-3)
    assert rows[2]["dV_over_V"] == pytest.approx(SPEEDS[2] / slow - 1, abs=2e-3)
    v0 = rows[2]["V0_mps"]
    assert rows[2]["d_macro"] == pytest.approx(1 - (rows[2]["V_mps"] / v0) ** 2
                                               / (1 - STRAINS[2]), abs=1e-12)
    md = report_stage(cfg, run_dir).read_text()
    assert "against the initial state probed on the same kind of mesh: V0 = 2646" in md
    assert "not like for like" not in md
    # the doublet's pair across the change of mesh is named, with the mesh's own shift
    shift = re.search(r"carry that change: e0\.0040 → e0\.0080 \(graded → uniform: "
                      r"(\S+) % in V on the initial state\)\.", md)
    assert float(shift.group(1)) == pytest.approx(-2.0, abs=0.05)


def test_without_its_reference_a_state_on_another_mesh_is_said_not_like_for_like(run_dir):
    cfg = load_config("small")
    rows = json.loads(measure_stage(cfg, run_dir).read_text())["states"]
    assert rows[2]["reference_wave_mesh"] == "graded"
    assert rows[2]["dV_over_V"] == pytest.approx(SPEEDS[2] / SPEEDS[0] - 1, abs=2e-3)
    md = report_stage(cfg, run_dir).read_text()
    assert "not like for like" in md
    assert "e0.0040 → e0.0080 (graded → uniform: not measured)" in md


def test_a_pair_mwcs_cannot_measure_skips_the_doublet_not_the_run(run_dir, monkeypatch):
    """MWCS refuses a change beyond its search (cemgran.dvv); the run keeps the rest."""
    from cemgran import dvv

    def beyond(*args, **kwargs):
        assert kwargs["max_dvv"] >= 0.2      # consecutive states differ by several per cent
        raise ValueError("mwcs: the global stretch of trace(s) [0] is at the bound")

    monkeypatch.setattr(dvv, "doublet_series", beyond)
    analysis = json.loads(measure_stage(load_config("small"), run_dir).read_text())
    assert analysis["doublet"] == []
    assert analysis["doublet_skipped"].startswith("doublet at 1.5 MHz skipped: mwcs:")
    assert analysis["states"][2]["V_mps"] == pytest.approx(1e3 * SPEEDS[2], rel=2e-3)


def test_the_anisotropy_is_compared_along_and_across_the_compression(run_dir):
    """§4 compresses along x; a run compressed along y compares its y-velocity and y-bonds
    with the paper's x ones."""
    from cemgran.config import with_value
    from cemgran.report import run_values

    an = [{"name": "initial", "strain": 0.0, "Vx_mps": 2650.0, "Vy_mps": 2620.0,
           "dVx_over_Vx": 0.0, "dVy_over_Vy": 0.0, "d_ave_x": 0.0, "d_ave_y": 0.0},
          {"name": "e0.0084", "strain": 0.0084, "Vx_mps": 2610.0, "Vy_mps": 2450.0,
           "dVx_over_Vx": -0.014, "dVy_over_Vy": -0.066, "d_ave_x": 0.001, "d_ave_y": 0.004}]
    for axis, along, ratio, bonds in (("y", -0.066, 0.066 / 0.014, 4.0),
                                      ("x", -0.014, 0.014 / 0.066, 0.25)):
        cfg = with_value(load_config("small"), "loading.axis", axis)
        vals = run_values(cfg, run_dir, {"states": [], "anisotropy": an})
        assert vals["dV_along_final"] == along
        assert vals["dV_along_over_across_final"] == pytest.approx(ratio, rel=1e-12)
        assert vals["bond_damage_along_over_across_final"] == pytest.approx(bonds, rel=1e-12)
        assert (vals["Vx0_mps"], vals["Vy0_mps"]) == (2650.0, 2620.0)
