"""Values of the report that come from the loading curve and states: the wave modulus ρV0²,
the body-to-body contacts, the crushed bonds."""

import h5py
import numpy as np
import pytest

from cemgran.config import load_config
from cemgran.report import (
    contact_record,
    contacts_markdown,
    crossing_markdown,
    crossing_record,
    crush_markdown,
    crush_record,
    fold_markdown,
    fold_record,
    loading_status,
    wave_modulus,
)


def write_curve(path, strain, body_contacts, packing_fraction, area):
    with h5py.File(path, "w") as f:
        c = f.create_group("curve")
        c["strain"] = strain
        c["body_contacts"] = body_contacts
        c["packing_fraction"] = packing_fraction
        c["area"] = area
        c["eroded_area"] = np.zeros(len(strain))
        f.attrs["completed"] = 1


def test_the_wave_modulus_of_the_papers_sample_is_its_14_95_gpa(tmp_path):
    """The paper's sample: beads 77.2 %, cement 4.88 % of the 30 × 10 mm cell, V_y0 =
    2690 m/s: ρ = 2066 kg/m³ and ρV² = 14.95 GPa (§2.1, §3.3)."""
    cfg = load_config("paper")
    cell = cfg.cell.width * cfg.cell.height
    write_curve(tmp_path / "loading.h5", [0.0, 2e-4], [0, 0], [0.0, 0.772],
                [cell, (0.772 + 0.0488) * cell])
    analysis = {"states": [{"name": "initial", "V_mps": 2690.0}]}
    assert wave_modulus(cfg, tmp_path, analysis) == pytest.approx(14.95, rel=2e-3)
    assert wave_modulus(cfg, tmp_path, {"states": []}) is None


def test_body_contacts_are_counted_from_the_curve(tmp_path):
    write_curve(tmp_path / "loading.h5", [0.0, 1e-3, 2e-3, 3e-3, 4e-3], [0, 0, 3, 0, 5],
                [0.77] * 5, [1.0] * 5)
    with h5py.File(tmp_path / "loading.h5") as f:
        rec = contact_record(f)
    assert rec == {"body_contacts_max": 5, "steps_with_body_contacts": 2,
                   "strain_first_body_contact": 2e-3, "contact_body_pairs": None,
                   "contact_bead_pairs": None,      # no contact/ group: not recorded
                   "contact_own_bead_pairs": None}
    assert "were not recorded" in contacts_markdown(rec)
    assert "no two bodies touched" in contacts_markdown(dict(rec, contact_body_pairs=0))
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        f.attrs["contact_body_pairs"], f.attrs["contact_bead_pairs"] = 4, 1
    status = loading_status(load_config("small"), tmp_path)
    assert status["body_contacts_max"] == 5 and status["eroded_triangles"] == 0
    assert status["contact_body_pairs"] == 4 and status["contact_bead_pairs"] == 1
    text = contacts_markdown(status)
    assert "4 pairs of bodies" in text and "1 bead against bead" in text
    assert "from ε = 0.200 %" in text and "at most 5 contact points" in text
    assert "its own beads" not in text          # not recorded: not claimed
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        f.attrs["contact_own_bead_pairs"] = 2
    text = contacts_markdown(loading_status(load_config("small"), tmp_path))
    assert "2 a bond against one of its own beads" in text


def test_crushed_bonds_are_counted_from_the_states(tmp_path):
    """Three stored states out of step order: the last by load step has two bonds below
    90 % of their packed area, the first crushed bond appears at 1.2 %."""
    write_curve(tmp_path / "loading.h5", [0.0, 1e-3], [0, 0], [0.77] * 2, [1.0] * 2)
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        for name, step, strain, ratio in (("e0.0154-stop", 78, 0.0154, [0.71, 0.99, 0.88]),
                                          ("initial", 0, 0.0, [1.01, 0.99, 1.0]),
                                          ("e0.0120", 60, 0.012, [0.89, 0.99, 0.95])):
            g = f.create_group(f"states/{name}")
            g.attrs["step"], g.attrs["strain"] = step, strain
            g["bond_area_ratio"] = np.array(ratio)
            g.attrs["crushed_bonds"] = int(np.sum(np.array(ratio) < 0.9))
        rec = crush_record(f)
    assert rec == {"crushed_bonds_last": 2, "crushed_state_last": "e0.0154-stop",
                   "strain_first_crushed": 0.012, "most_crushed_bond": 0,
                   "most_crushed_ratio": 0.71}
    assert crush_markdown(rec) == (
        "Crushed bonds (meshed area below 90 % of the packed one): 2 at the last stored "
        "state (e0.0154-stop), the first from ε = 1.20 %; the most crushed, bond 0, covers "
        "71 % of its packed area.\n\n")
    assert loading_status(load_config("small"), tmp_path)["crushed_bonds_last"] == 2
    # a file whose states do not carry the ratios says nothing
    write_curve(tmp_path / "old.h5", [0.0, 1e-3], [0, 0], [0.77] * 2, [1.0] * 2)
    with h5py.File(tmp_path / "old.h5") as f:
        assert crush_markdown(crush_record(f)) == ""


def test_bodies_crossing_are_reported_from_the_first_state_that_has_them(tmp_path):
    """States out of step order: the first by load step with a vertex inside another body
    (1.2 %) is reported, with its deepest vertex, named as the stop reasons name bodies."""
    write_curve(tmp_path / "loading.h5", [0.0, 1e-3], [0, 0], [0.77] * 2, [1.0] * 2)
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        for name, step, strain, n in (("e0.0140", 70, 0.014, 3), ("initial", 0, 0.0, 0),
                                      ("e0.0120", 60, 0.012, 2)):
            g = f.create_group(f"states/{name}")
            g.attrs.update(step=step, strain=strain, crossing_vertices=n)
            if n:
                g.attrs.update(crossing_regions=[131, 100764], crossing_at_mm=[22.27, 5.4],
                               crossing_depth_mm=1e-3 * n)
        rec = crossing_record(f)
    assert rec == {"strain_first_crossing": 0.012, "crossing_state": "e0.0120",
                   "crossing_vertices": 2, "crossing_regions": [131, 100764],
                   "crossing_at_mm": [22.27, 5.4], "crossing_depth_mm": 2e-3}
    text = crossing_markdown(rec)
    assert "from the state e0.0120 on (ε = 1.20 %): 2 free-surface vertices" in text
    assert "the deepest, of bead 130, lies 2.00 µm inside bond 763 at (22.270, 5.400)" in text
    assert loading_status(load_config("small"), tmp_path)["crossing_state"] == "e0.0120"
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        for name in ("e0.0120", "e0.0140"):
            f[f"states/{name}"].attrs["crossing_vertices"] = 0
        assert crossing_markdown(crossing_record(f)) == ""


def test_folded_bonds_are_reported_from_the_first_state_that_has_them(tmp_path):
    """States out of step order: the first by load step with a junction under 90° (0.54 %)
    names where folding starts; the count and least angle are the last state's."""
    write_curve(tmp_path / "loading.h5", [0.0, 1e-3], [0, 0], [0.77] * 2, [1.0] * 2)
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        for name, step, strain, n, least in (("e0.0065", 33, 0.0064, 118, 4.8),
                                             ("initial", 0, 0.0, 0, 143.6),
                                             ("e0.0054", 27, 0.0054, 39, 5.0),
                                             ("e0.0040", 20, 0.004, 0, 112.7)):
            g = f.create_group(f"states/{name}")
            g.attrs.update(step=step, strain=strain, junctions_folded=n,
                           junction_void_min_deg=least)
        rec = fold_record(f)
    assert rec == {"strain_first_fold": 0.0054, "fold_state": "e0.0054",
                   "junctions_folded_last": 118, "junction_void_min_deg": 4.8}
    text = fold_markdown(rec)
    assert "from the state e0.0054 on (ε = 0.54 %)" in text
    assert "118 junctions" in text and "the least 4.8°" in text
    assert loading_status(load_config("small"), tmp_path)["fold_state"] == "e0.0054"
    with h5py.File(tmp_path / "loading.h5", "a") as f:
        for name in ("e0.0054", "e0.0065"):
            f[f"states/{name}"].attrs["junctions_folded"] = 0
        assert fold_markdown(fold_record(f)) == ""
    # states written before the count say nothing
    write_curve(tmp_path / "old.h5", [0.0, 1e-3], [0, 0], [0.77] * 2, [1.0] * 2)
    with h5py.File(tmp_path / "old.h5") as f:
        assert fold_record(f)["junctions_folded_last"] is None
