"""The packing: fraction, counts, area ratio, gaps, walls, isotropy, reproducibility, files."""

import logging

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

from cemgran.config import ConfigError, preset, with_value
from cemgran.packing import (
    GapLaw,
    PackingError,
    bond_area,
    bond_outline,
    bond_overlaps,
    bond_rho_range,
    cement_shares,
    fabric_statistics,
    generate_packing,
    meniscus,
    pack_stage,
    read_packing,
    segment_area,
    write_packing,
)

# The small sample (21 beads in 6 x 3 mm) jams short of the paper's gap range: it packs
# with gaps in [1, 20] µm.
SMALL = {"packing.n_bonds": 40, "packing.g_min": 0.001, "packing.g_max": 0.02}


def _cfg(name="small", **over):
    cfg = preset(name)
    if name == "small":
        for k, v in SMALL.items():
            cfg = with_value(cfg, k, v)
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
    ra, rb, rho, theta = 0.4, 0.6, 0.08, np.radians(30)
    d = np.hypot(*(cb - ca))
    exact = bond_area(ra, rb, d - 0.0, rho, theta)
    poly = bond_outline(ca, cb, ra, rb, rho, theta, n_arc=4000)
    assert _polygon_area(poly) > 0  # CCW
    assert _polygon_area(poly) == pytest.approx(float(exact), rel=1e-6)


def test_meniscus_meets_both_beads_at_the_contact_angle():
    ra, rb, g, theta = 0.4, 0.55, 0.003, np.radians(30)
    d = ra + rb + g
    for rho in (0.02, 0.1, 0.5):
        m = meniscus(ra, rb, d, rho, theta)
        c = np.array([float(m["cx"]), float(m["cy"])])
        for centre, r, psi, sign in ((np.zeros(2), ra, m["psi_a"], 1), (np.array([d, 0.0]), rb,
                                                                       m["psi_b"], -1)):
            p = centre + r * np.array([sign * np.cos(psi), np.sin(psi)])
            assert np.hypot(*(p - c)) == pytest.approx(rho, rel=1e-12)   # on the arc
            n_bead, n_arc = (p - centre) / r, (p - c) / rho
            # the wedge of cement between the two surfaces is the contact angle
            assert np.pi - np.arccos(np.dot(n_bead, n_arc)) == pytest.approx(theta, rel=1e-9)
        assert 0 < float(m["neck"]) < float(m["cy"])
    # wider meniscus, wider and larger bond
    a = [float(meniscus(ra, rb, d, r, theta)["area"]) for r in (0.02, 0.1, 0.5)]
    assert a == sorted(a)


def test_gap_law_is_uniform_symmetric_and_seeded():
    law = GapLaw(g_min=0.001, g_max=0.06, seed=5, n=1000)
    i, j = np.triu_indices(300, 1)
    g = law.pair(i, j)
    assert np.array_equal(g, law.pair(j, i))
    assert g.min() >= 0.001 and g.max() <= 0.06
    # uniform: each tenth of the range holds a tenth of the pairs (44850 pairs)
    counts, _ = np.histogram(g, bins=10, range=(0.001, 0.06))
    assert np.all(np.abs(counts / len(g) - 0.1) < 0.01)
    assert not np.array_equal(g, GapLaw(0.001, 0.06, 6, 1000).pair(i, j))


def test_cement_shares_follow_the_coat_of_each_bead():
    radius = np.array([0.3, 0.6, 0.5])
    pair = np.array([[0, 1], [1, 2]])
    share = cement_shares(radius, pair)
    # bead 1 has two bonds: half its perimeter's coat goes to each
    assert share == pytest.approx([2 * np.pi * (0.3 + 0.3), 2 * np.pi * (0.3 + 0.5)])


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
        # No length-orientation correlation: M·r² ~ χ²₂ (mean 2), P(> 14) ≈ 1e-3.
        assert m * st["length_angle_correlation"] ** 2 < 14, seed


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
    pairs = tree.query_pairs(2 * pk.radius.max() + p.g_max, output_type="ndarray")
    d = np.linalg.norm(pk.center[pairs[:, 0]] - pk.center[pairs[:, 1]], axis=1)
    assert np.all(d - pk.radius[pairs].sum(1) >= p.g_min * (1 - 1e-9))
    # Walls: cut beads sit exactly wall_cut deep, the others at least g_min off.
    gaps = pk.wall_gaps()
    assert np.allclose(gaps[pk.cut], -p.wall_cut, atol=1e-12)
    assert np.all(gaps[~pk.cut] >= p.g_min * (1 - 1e-9))
    assert pk.cut.any(axis=0).all()  # every wall carries beads
    # Bonds: the recorded geometry.
    assert np.all(pk.pair[:, 0] < pk.pair[:, 1])
    assert len({tuple(x) for x in pk.pair}) == pk.n_bonds
    assert np.all((pk.angle >= 0) & (pk.angle < np.pi))
    assert np.all(pk.length >= p.g_min * (1 - 1e-9))
    assert np.all(pk.halfwidth > 0)
    shape = pk.bond_geometry()
    assert np.all(shape["psi"] > 0) and np.all(shape["psi"] <= np.radians(44) * (1 + 1e-9))
    # the narrowest transverse section is at least as wide as the gap (or 0.1 mm)
    assert np.all(2 * shape["neck"] >= np.minimum(pk.length, 0.1) * (1 - 1e-6))
    # Bonds keep the clearance from each other (unless they share a bead) and from
    # third beads: no bond overlaps another body.
    bad = [(k, m) for k, m in bond_overlaps(pk, p.bond_clearance)
           if not np.isin(pk.pair[k], pk.pair[m]).any()]
    assert bad == []
    for k, ((a, b), poly) in enumerate(zip(pk.pair, pk.outlines(24))):
        near = [m for m in tree.query_ball_point(poly.mean(0), 2.5 * pk.radius.max())
                if m not in (a, b)]
        if near:
            dist = np.linalg.norm(poly[None] - pk.center[near][:, None], axis=2).min(1)
            assert np.all(dist >= pk.radius[near] + p.bond_clearance * 0.999), k
    # Bond areas: the analytic formula, positive.
    assert np.all(pk.area > 0)


def test_bonds_on_one_bead_are_separated_on_its_surface(medium_packings):
    pk = medium_packings[2]
    clearance = _medium(2).packing.bond_clearance
    vec = pk.center[pk.pair[:, 1]] - pk.center[pk.pair[:, 0]]
    ang = np.arctan2(vec[:, 1], vec[:, 0])
    psi = pk.bond_geometry()["psi"]
    for i in range(pk.n_beads):
        dirs, betas = [], []
        for k in np.flatnonzero((pk.pair == i).any(1)):
            first = pk.pair[k, 0] == i
            dirs.append(ang[k] if first else ang[k] + np.pi)
            betas.append(psi[k, 0] if first else psi[k, 1])
        for x in range(len(dirs)):
            for y in range(x + 1, len(dirs)):
                alpha = abs((dirs[x] - dirs[y] + np.pi) % (2 * np.pi) - np.pi)
                assert betas[x] + betas[y] + clearance / pk.radius[i] <= alpha + 1e-6


def test_bond_widths_vary_with_the_cement_share(medium_packings):
    pk = medium_packings[1]
    share = cement_shares(pk.radius, pk.pair)
    # A bond given more than its share is one at its narrowest admissible shape.
    more = pk.area > 1.0001 * pk.lam * share
    r = pk.radius[pk.pair]
    rho_lo, _ = bond_rho_range(r[:, 0], r[:, 1], pk.distance, pk.contact_angle)
    assert np.allclose(pk.rho[more], rho_lo[more], rtol=1e-6)
    # widths differ from bond to bond (no single half-width factor)
    lam = pk.halfwidth / pk.radius[pk.pair].min(1)
    assert np.std(lam) / np.mean(lam) > 0.1
    # most bonds hold exactly their share of the coat
    exact = np.isclose(pk.area, pk.lam * share, rtol=1e-6)
    assert exact.mean() > 0.5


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
    with pytest.raises(ConfigError, match="packing.g_max"):
        generate_packing(_cfg(packing__g_max=0.0005))
    with pytest.raises(ConfigError, match="packing.bond_contact_angle"):
        generate_packing(_cfg(packing__bond_contact_angle=60.0))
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


def test_pack_stage_writes_the_packing_and_no_figure(tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="cemgran"):
        path = pack_stage(_cfg(), tmp_path)
    assert path == tmp_path / "packing.h5" and path.is_file()
    assert not (tmp_path / "figures").exists()       # Figure 2 is the report's
    out = caplog.text                                 # the summary is logged, not printed
    assert "21 beads" in out and "40 bonds" in out


# ----------------------------------------------------------------------------- the paper's sample


@pytest.fixture(scope="module")
def paper_packings():
    return {s: generate_packing(with_value(preset("paper"), "packing.seed", s))
            for s in (1, 2, 3)}


def test_paper_packings_have_the_paper_s_counts_and_areas(paper_packings):
    for pk in paper_packings.values():
        assert pk.n_beads == 382 and pk.n_bonds == 956
        assert abs(pk.packing_fraction - 0.772) < 1e-6
        assert pk.bond_bead_area_ratio == pytest.approx(0.0632, rel=1e-6)


def test_paper_bond_lengths_are_continuous_down_to_a_micron(paper_packings):
    """Fig. 2c: lengths tend towards zero, no value collects a peak, most below 0.05 mm."""
    for seed, pk in paper_packings.items():
        st = fabric_statistics(pk)
        assert st["length_min_mm"] <= 0.002, seed
        assert st["length_densest_2um_fraction"] <= 0.05, seed
        assert st["length_fraction_below_0.05mm"] > 0.5, seed
        assert st["length_median_mm"] < 0.05, seed
        # continuous: every 5-µm bin below 50 µm holds bonds
        counts, _ = np.histogram(pk.length, bins=10, range=(0.0, 0.05))
        assert np.all(counts > 0), (seed, counts)


def test_paper_fabric_is_isotropic_without_length_angle_correlation(paper_packings):
    for seed, pk in paper_packings.items():
        st = fabric_statistics(pk)
        m = pk.n_bonds
        assert m * st["fabric_anisotropy"] ** 2 / 4 < 8, seed
        assert m * st["length_angle_correlation"] ** 2 < 14, seed
        # short bonds (lower quartile) are as isotropic as the rest
        short = pk.length < np.quantile(pk.length, 0.25)
        z = np.exp(2j * pk.angle[short]).mean()
        assert short.sum() * abs(z) ** 2 < 8, seed


def test_paper_beads_near_the_walls_sit_at_gaps_down_to_microns(paper_packings):
    """New bead–wall contacts can form early: the nearest free beads of the walls sit at
    continuous gaps reaching a few µm, not at one floor."""
    for seed, pk in paper_packings.items():
        wg = pk.wall_gaps()
        free = np.where(pk.cut, np.inf, wg)
        nearest = np.sort(free, axis=0)[:3]          # three nearest free beads per wall
        assert np.min(free) < 0.005, seed
        # the loaded walls (bottom, top) both have a free bead that reaches them within
        # 0.3 % of strain of the 10-mm cell (the paper's early new contacts, §3.3)
        assert nearest[0, 0] < 0.03 and nearest[0, 2] < 0.03, (seed, nearest[0])
        near = free[np.isfinite(free)]
        near = near[near < 0.02]
        assert len(near) >= 3 and len(np.unique(np.round(near, 6))) == len(near), seed


def test_paper_long_walls_carry_about_the_paper_s_26_beads(paper_packings):
    """The paper's reception wall carries 26 beads (§3.2, Fig. 10): each long wall of the
    cell carries 20 to 32 at the start, so the wave enters and leaves through a full row of
    contacts and the contacts that come in during the loading are few."""
    for seed, pk in paper_packings.items():
        bottom, top = int(pk.cut[:, 0].sum()), int(pk.cut[:, 2].sum())
        assert 20 <= bottom <= 32 and 20 <= top <= 32, (seed, bottom, top)


def test_paper_bonds_overlap_no_third_body(paper_packings):
    pk = paper_packings[2]
    _check_geometry(pk, with_value(preset("paper"), "packing.seed", 2))


def test_every_dataset_of_packing_h5_with_a_unit_says_it(tmp_path):
    from cemgran.config import load_config
    from cemgran.packing import pack_stage

    path = pack_stage(load_config("small"), tmp_path)
    missing = []
    with h5py.File(path) as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and obj.dtype.kind == "f" \
                    and "units" not in obj.attrs:
                missing.append(name)
        f.visititems(visit)
        assert f["bonds/length"].attrs["units"] == "mm"
    assert missing == []
