"""The packing: fraction, counts, area ratio, gaps, walls, isotropy, reproducibility, files."""

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

from cemgran.config import ConfigError, preset, with_value
from cemgran.packing import (
    PackingError,
    bond_area,
    bond_outline,
    bond_overlaps,
    fabric_statistics,
    generate_packing,
    pack_stage,
    read_packing,
    segment_area,
    strip_disk_area,
    write_packing,
)


def _cfg(name="small", **over):
    cfg = preset(name)
    # The small preset's 52 bonds do not fit 21 beads without crossings (see report).
    if name == "small":
        cfg = with_value(cfg, "packing.n_bonds", 40)
    for k, v in over.items():
        cfg = with_value(cfg, k.replace("__", "."), v)
    return cfg


def _medium(seed):
    """12 × 6 mm, 84 beads: big enough for fabric statistics, fast (< 1 s)."""
    return _cfg("small", cell__width=12.0, cell__height=6.0, packing__n_beads=84,
                packing__n_bonds=190, packing__seed=seed)


@pytest.fixture(scope="module")
def medium_packings():
    return {s: generate_packing(_medium(s)) for s in (1, 2, 3, 4)}


def _polygon_area(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


# ----------------------------------------------------------------------------- geometry


def test_bond_area_formula_against_a_fine_polygon():
    ca, cb = np.array([0.3, -0.2]), np.array([1.1, 0.45])
    ra, rb, w = 0.4, 0.6, 0.25
    d = np.hypot(*(cb - ca))
    exact = bond_area(np.array([ra]), np.array([rb]), np.array([d]), np.array([w]))[0]
    poly = bond_outline(ca, cb, ra, rb, w, n_arc=4000)
    assert _polygon_area(poly) > 0  # CCW
    assert _polygon_area(poly) == pytest.approx(exact, rel=1e-6)
    # S(R, w) is half the disk when w = R.
    assert strip_disk_area(np.array(0.5), np.array(0.5)) == pytest.approx(np.pi * 0.25 / 2)


def test_segment_area_against_integration():
    r, c = 0.45, 0.01
    y = np.linspace(r - c, r, 200001)
    numeric = np.trapezoid(2 * np.sqrt(np.maximum(r**2 - y**2, 0)), y)
    assert float(segment_area(r, c)) == pytest.approx(numeric, rel=1e-6)
    assert float(segment_area(r, 0.0)) == 0.0


# ----------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_small_packing_hits_its_targets(seed):
    cfg = _cfg(packing__seed=seed)
    p = cfg.packing
    pk = generate_packing(cfg)
    assert pk.n_beads == p.n_beads and pk.n_bonds == p.n_bonds
    assert abs(pk.packing_fraction - p.packing_fraction) < 1e-6
    assert pk.bond_bead_area_ratio == pytest.approx(p.bond_bead_area_ratio, rel=1e-2)
    _check_geometry(pk, cfg)


def test_medium_packings_hit_targets_and_are_isotropic(medium_packings):
    for seed, pk in medium_packings.items():
        cfg = _medium(seed)
        assert abs(pk.packing_fraction - cfg.packing.packing_fraction) < 1e-6
        assert pk.n_bonds == cfg.packing.n_bonds
        assert pk.bond_bead_area_ratio == pytest.approx(cfg.packing.bond_bead_area_ratio,
                                                        rel=1e-2)
        _check_geometry(pk, cfg)
        st = fabric_statistics(pk)
        m = pk.n_bonds
        # For M isotropic directions M·a²/4 is ~ Exp(1) (a = 2|<e^{2iθ}>|): P(> 8) = 3e-4.
        assert m * st["fabric_anisotropy"] ** 2 / 4 < 8, (seed, st["fabric_anisotropy"])
        # No length-orientation correlation (|r| ~ 1/√M).
        assert abs(st["length_cos2theta_correlation"]) < 4 / np.sqrt(m)


def test_anisotropy_measure_detects_a_biased_fabric(medium_packings):
    # The same statistics on a fabric stretched along x must flag it.
    pk = medium_packings[1]
    import dataclasses

    stretched = dataclasses.replace(pk, center=pk.center * np.array([1.0, 0.3]))
    assert fabric_statistics(stretched)["fabric_anisotropy"] > 0.3


def _check_geometry(pk, cfg):
    p = cfg.packing
    # No overlap, every gap at least g_min (all pairs within reach).
    tree = cKDTree(pk.center)
    pairs = tree.query_pairs(2 * pk.radius.max() + p.g_min, output_type="ndarray")
    d = np.linalg.norm(pk.center[pairs[:, 0]] - pk.center[pairs[:, 1]], axis=1)
    assert np.all(d - pk.radius[pairs].sum(1) >= p.g_min * (1 - 1e-9))
    # Walls: cut beads sit exactly wall_cut deep, the others keep wall_contact_gap.
    gaps = pk.wall_gaps()
    assert np.allclose(gaps[pk.cut], -p.wall_cut, atol=1e-12)
    assert np.all(gaps[~pk.cut] >= p.wall_contact_gap - 1e-9)
    assert pk.cut.any(axis=0).all()  # every wall carries beads
    # Bonds: the recorded geometry.
    assert np.all(pk.pair[:, 0] < pk.pair[:, 1])
    assert len({tuple(x) for x in pk.pair}) == pk.n_bonds
    assert np.all((pk.angle >= 0) & (pk.angle < np.pi))
    assert np.all(pk.length >= p.g_min * (1 - 1e-9))
    assert np.all(pk.halfwidth > 0)
    assert np.all(pk.halfwidth <= pk.lam * pk.radius[pk.pair].min(1) * (1 + 1e-12))
    # Bonds keep g_min from each other (unless they share a bead) and from third beads.
    bad = [(k, m) for k, m in bond_overlaps(pk, p.g_min)
           if not np.isin(pk.pair[k], pk.pair[m]).any()]
    assert bad == []
    for k, ((a, b), w) in enumerate(zip(pk.pair, pk.halfwidth)):
        poly = bond_outline(pk.center[a], pk.center[b], pk.radius[a], pk.radius[b], w, 24)
        near = [m for m in tree.query_ball_point(poly.mean(0), 2.5 * pk.radius.max())
                if m not in (a, b)]
        if near:
            dist = np.linalg.norm(poly[None] - pk.center[near][:, None], axis=2).min(1)
            assert np.all(dist >= pk.radius[near] + p.g_min * 0.999), k
    # Bond areas: the analytic formula, positive.
    assert np.all(pk.area > 0)


def test_bonds_on_one_bead_are_separated_on_its_surface(medium_packings):
    pk = medium_packings[2]
    vec = pk.center[pk.pair[:, 1]] - pk.center[pk.pair[:, 0]]
    ang = np.arctan2(vec[:, 1], vec[:, 0])
    for i in range(pk.n_beads):
        dirs, betas = [], []
        for k in np.flatnonzero((pk.pair == i).any(1)):
            a = ang[k] if pk.pair[k, 0] == i else ang[k] + np.pi
            dirs.append(a)
            betas.append(np.arcsin(pk.halfwidth[k] / pk.radius[i]))
        for x in range(len(dirs)):
            for y in range(x + 1, len(dirs)):
                alpha = abs((dirs[x] - dirs[y] + np.pi) % (2 * np.pi) - np.pi)
                assert betas[x] + betas[y] + pk.g_min / pk.radius[i] <= alpha + 1e-9


def test_fabric_statistics_are_densities(medium_packings):
    st = fabric_statistics(medium_packings[3])
    pe, pd = st["polar_edges"], st["polar_density"]
    assert np.sum(pd * np.diff(pe)) == pytest.approx(1.0)
    half = len(pd) // 2
    assert np.allclose(pd[:half], pd[half:])  # θ and θ + π both counted
    le, ld = st["length_edges"], st["length_density"]
    assert np.sum(ld * np.diff(le)) == pytest.approx(1.0)
    assert np.trace(st["fabric_tensor"]) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- reproducibility


def test_same_seed_same_arrays_and_different_seed_differs():
    a = generate_packing(_cfg(packing__seed=7))
    b = generate_packing(_cfg(packing__seed=7))
    c = generate_packing(_cfg(packing__seed=8))
    for name in ("center", "radius", "cut", "pair", "halfwidth"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.center, c.center)
    assert not np.array_equal(np.sort(a.radius), np.sort(c.radius))


# ----------------------------------------------------------------------------- invalid input


def test_invalid_inputs_are_rejected_with_the_key():
    with pytest.raises(ConfigError, match="packing.kind"):
        generate_packing(preset("block"))
    with pytest.raises(ConfigError, match="packing.packing_fraction"):
        generate_packing(with_value(preset("small"), "packing.packing_fraction", 0.95))
    with pytest.raises(ConfigError, match="packing.g_min"):
        generate_packing(with_value(preset("small"), "packing.g_min", -0.01))
    with pytest.raises(PackingError, match="packing.n_bonds"):
        generate_packing(_cfg(packing__n_bonds=60))
    with pytest.raises(PackingError, match="packing.bond_bead_area_ratio"):
        generate_packing(_cfg(packing__bond_bead_area_ratio=0.3))


# ----------------------------------------------------------------------------- files


def test_h5_layout_and_round_trip(tmp_path):
    cfg = _cfg(packing__seed=3)
    pk = generate_packing(cfg)
    path = write_packing(pk, tmp_path / "packing.h5", cfg)
    with h5py.File(path) as f:
        for key in ("beads/center", "beads/radius", "bonds/pair", "bonds/area",
                    "bonds/angle", "bonds/length", "stats/polar_density",
                    "stats/length_density"):
            assert key in f, key
        assert f["beads/center"].shape == (pk.n_beads, 2)
        assert f["bonds/pair"].shape == (pk.n_bonds, 2)
        for key in ("width", "height", "packing_fraction", "seed", "config_toml",
                    "git_revision", "gmsh_version"):
            assert key in f.attrs, key
        assert f.attrs["packing_fraction"] == pytest.approx(cfg.packing.packing_fraction)
        assert int(f.attrs["seed"]) == 3
        assert np.allclose(f["bonds/area"][...], pk.area)
        assert f["stats"].attrs["n_bonds"] == pk.n_bonds
    back = read_packing(path)
    for name in ("center", "radius", "cut", "pair", "halfwidth"):
        assert np.array_equal(getattr(back, name), getattr(pk, name)), name
    assert back.packing_fraction == pytest.approx(pk.packing_fraction, abs=1e-15)


def test_pack_stage_writes_file_and_figure(tmp_path, capsys):
    path = pack_stage(_cfg(), tmp_path)
    assert path == tmp_path / "packing.h5" and path.is_file()
    assert (tmp_path / "figures" / "fig2_packing.png").stat().st_size > 10000
    assert (tmp_path / "figures" / "fig2_packing.pdf").is_file()
    out = capsys.readouterr().out
    assert "21 beads" in out and "40 bonds" in out


@pytest.mark.slow
def test_paper_packing():
    cfg = preset("paper")
    pk = generate_packing(cfg)
    st = fabric_statistics(pk)
    assert pk.n_beads == 382 and pk.n_bonds == 956
    assert abs(pk.packing_fraction - 0.772) < 1e-6
    assert pk.bond_bead_area_ratio == pytest.approx(0.0632, rel=1e-2)
    assert st["fabric_anisotropy"] < 0.1
    # As in the paper, most bonds are shorter than 50 µm.
    assert st["bonds_length_below_0.05mm"] > pk.n_bonds / 2
    _check_geometry(pk, cfg)
