"""Macroscopic damage of eq. (1), bond classes and damage against bond angle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cemgran import damage


def test_d_macro_equation_1():
    # a modulus drop of 30 % at 1 % strain: V*² = V0² (M*/M0)(ρ0/ρ*) = V0² 0.7 (1 - ε)
    v0, eps = 2.7, 0.01
    v = v0 * math.sqrt(0.7 * (1 - eps))
    assert damage.d_macro(v, v0, eps) == pytest.approx(0.3, abs=1e-14)
    assert damage.d_macro(v0, v0, 0.0) == 0.0
    # compaction alone (same velocity) reads as a slight negative damage
    assert damage.d_macro(v0, v0, 0.01) == pytest.approx(1 - 1 / 0.99)
    arr = damage.d_macro(np.array([v0, v]), v0, np.array([0.0, eps]))
    np.testing.assert_allclose(arr, [0.0, 0.3], atol=1e-14)
    for bad in [{"v": -1.0, "v0": v0, "strain": 0.0}, {"v": v, "v0": 0.0, "strain": 0.0},
                {"v": v, "v0": v0, "strain": 1.0}, {"v": np.nan, "v0": v0, "strain": 0.0}]:
        with pytest.raises(ValueError):
            damage.d_macro(**bad)


def test_d_macro_error_matches_finite_differences():
    v, v0, eps, ev, ev0 = 2.5, 2.7, 0.008, 0.01, 0.02
    h = 1e-7
    dv = (damage.d_macro(v + h, v0, eps) - damage.d_macro(v - h, v0, eps)) / (2 * h)
    dv0 = (damage.d_macro(v, v0 + h, eps) - damage.d_macro(v, v0 - h, eps)) / (2 * h)
    expected = math.hypot(dv * ev, dv0 * ev0)
    assert damage.d_macro_error(v, v0, eps, ev, ev0) == pytest.approx(expected, rel=1e-6)


def test_damage_ratio_and_d_ave():
    np.testing.assert_allclose(damage.damage_ratio([0.2, 0.1], [0.005, 0.0]), [40.0, np.nan])
    assert damage.d_ave([1.0, 2.0, 0.5], 350.0) == pytest.approx(3.5 / 350.0)
    with pytest.raises(ValueError, match="sample_area"):
        damage.d_ave([1.0], 0.0)


@pytest.mark.parametrize("angle, cls", [
    (0.0, "x"), (math.pi / 6, "x"), (-math.pi / 6, "x"), (5 * math.pi / 6, "x"),
    (math.pi + 0.1, "x"), (math.pi / 6 + 1e-3, "other"), (math.pi / 3, "y"),
    (math.pi / 2, "y"), (2 * math.pi / 3, "y"), (-math.pi / 2, "y"),
    (2 * math.pi / 3 + 1e-3, "other"), (math.pi / 4, "other"), (3 * math.pi, "x")])
def test_bond_classes_modulo_pi(angle, cls):
    assert damage.bond_class(angle) == cls


def test_bond_angles_from_centres():
    a = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    b = np.array([[1.0, 0.0], [0.0, -2.0], [0.0, 0.0]])
    np.testing.assert_allclose(damage.bond_angles(a, b), [0.0, math.pi / 2, math.pi / 4])
    assert list(damage.bond_class(damage.bond_angles(a, b))) == ["x", "y", "other"]


def test_class_damage_partitions_d_ave():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-math.pi, math.pi, 500)
    integ = rng.random(500) * 1e-3
    area = 300.0
    t = damage.class_damage_table(integ, angles, area, bond_areas=np.full(500, 0.01))
    assert t["x"] + t["y"] + t["other"] == pytest.approx(t["total"], rel=1e-12)
    assert t["total"] == pytest.approx(damage.d_ave(integ, area))
    assert t["n_x"] + t["n_y"] + t["n_other"] == 500
    cls = damage.bond_class(angles)
    assert t["x"] == pytest.approx(integ[cls == "x"].sum() / area)
    assert t["mean_y"] == pytest.approx(integ[cls == "y"].sum() / (0.01 * (cls == "y").sum()))
    dx, dy = damage.class_damage(integ, angles, area)
    assert (dx, dy) == (t["x"], t["y"])
    with pytest.raises(ValueError):
        damage.class_damage(integ[:-1], angles, area)


def test_bond_damage_integrals_from_triangles():
    region = np.array([1, 2, 100001, 100001, 100003, 5])
    area = np.array([1.0, 1.0, 0.5, 0.25, 0.1, 3.0])
    d = np.array([0.0, 0.0, 0.2, 0.4, 0.8, 0.0])
    out = damage.bond_damage_integrals(region, area, d, n_bonds=4)
    np.testing.assert_allclose(out, [0.5 * 0.2 + 0.25 * 0.4, 0.0, 0.08, 0.0])
    with pytest.raises(ValueError, match="beyond"):
        damage.bond_damage_integrals(region, area, d, n_bonds=2)


def test_damage_angle_histogram():
    angles = np.array([0.01, -0.01, math.pi / 2, math.pi - 0.02, math.pi / 4])
    integ = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    h = damage.damage_angle_histogram(angles, integ, bins=6)
    assert h["sum"].sum() == pytest.approx(integ.sum())
    assert h["count"].sum() == 5
    assert h["edges"][0] == pytest.approx(-math.pi / 2) and len(h["centres"]) == 6
    # the three near-horizontal bonds fall in the two central bins (x-bonds)
    centre = np.abs(h["centres"]) < math.pi / 6
    assert h["sum"][centre].sum() == pytest.approx(7.0)
    h0 = damage.damage_angle_histogram(angles, integ, bins=6, centred=False)
    assert h0["edges"][0] == 0.0 and np.all((h0["angle"] >= 0) & (h0["angle"] < math.pi))
