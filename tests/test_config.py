"""Configuration: presets, TOML round trip, overrides, validation messages."""

import math

import pytest

from cemgran.config import (
    PRESETS,
    ConfigError,
    RunConfig,
    load_config,
    parse_override,
    preset,
    state_name,
    validate,
    with_value,
)


@pytest.mark.parametrize("name", PRESETS)
def test_presets_validate_and_round_trip_through_toml(name, tmp_path):
    cfg = preset(name)
    validate(cfg)
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert load_config(None, path) == cfg


def test_paper_preset_holds_the_paper_values():
    cfg = preset("paper")
    assert (cfg.cell.width, cfg.cell.height) == (30.0, 10.0)
    p = cfg.packing
    assert (p.n_beads, p.n_bonds, p.r_min, p.r_max) == (382, 956, 0.3, 0.6)
    assert p.packing_fraction == 0.772 and p.bond_bead_area_ratio == 0.0632
    b = cfg.bonds
    assert (b.yield_MPa, b.eps_p_activation, b.eps_p_max, b.d_max) == (135.0, 0.02, 0.20, 0.8)
    assert cfg.loading.final_strain == 0.0158 and cfg.loading.axis == "y"
    assert cfg.probe.frequencies_MHz == (0.15, 1.5)
    x = preset("paper-x")
    assert x.loading.axis == "x" and x.loading.final_strain == 0.0217
    assert len(x.loading.states) == 6


def test_table1_moduli_and_speeds():
    cfg = preset("paper")
    # Table 1: M0 = 70.72 GPa, 5.18 GPa; c_p0 = 5200 and 2100 m/s (rounded in the paper).
    assert cfg.beads.M / 1e3 == pytest.approx(70.72, abs=0.01)
    assert cfg.bonds.M / 1e3 == pytest.approx(5.18, abs=0.01)
    assert cfg.beads.cp * 1e3 == pytest.approx(5215, abs=1)
    assert cfg.bonds.cp * 1e3 == pytest.approx(2079, abs=1)
    assert cfg.beads.cs * 1e3 == pytest.approx(3100, rel=0.02)
    # λ + 2μ = E(1-ν)/((1+ν)(1-2ν))
    E, nu = cfg.bonds.E, cfg.bonds.nu
    assert cfg.bonds.M == pytest.approx(E * (1 - nu) / ((1 + nu) * (1 - 2 * nu)))


def test_overrides_are_typed_and_applied_in_order():
    cfg = load_config("small", overrides=["packing.seed=7", "loading.axis=x",
                                          "loading.states=[0.0, 0.01]", "packing.seed=8",
                                          "probe.frequencies_MHz=0.5", "bonds.damage=false"])
    assert cfg.packing.seed == 8 and cfg.loading.axis == "x"
    assert cfg.loading.states == (0.0, 0.01)
    assert cfg.probe.frequencies_MHz == (0.5,)
    assert cfg.bonds.damage is False


@pytest.mark.parametrize("override, key, fragment", [
    ("bonds.E_GPa=-1", "bonds.E_GPa", "> 0"),
    ("beads.nu=0.5", "beads.nu", "< 0.5"),
    ("packing.packing_fraction=0.95", "packing.packing_fraction", "0.85"),
    ("packing.r_max=5", "packing.r_max", "half the smaller cell side"),
    ("loading.final_strain=0.5", "loading.final_strain", "mesh motion"),
    ("loading.axis=z", "loading.axis", '"x" or "y"'),
    ("loading.states=[0.0, 0.5]", "loading.states", "final_strain"),
    ("probe.frequencies_MHz=[-1.0]", "probe.frequencies_MHz", "(0, 20]"),
    ("probe.directions=['z']", "probe.directions", '"x"'),
    ("packing.n_beads=2000", "packing.n_beads", "beads of radius"),
    ("packing.seed=abc", "packing.seed", "int"),
    ("packing.nonsense=1", "packing.nonsense", "a key among"),
    ("dvv.mwcs_fmin_MHz=3.0", "dvv.mwcs_fmin_MHz", "mwcs_fmax_MHz"),
    ("loading.erosion_max_fraction=0.5", "loading.erosion_max_fraction", "< 0.1"),
    ("loading.max_iterations=0", "loading.max_iterations", ">= 1"),
    ("loading.tolerance=1.0", "loading.tolerance", "0 < value < 1"),
])
def test_invalid_values_are_rejected_naming_key_value_and_range(override, key, fragment):
    with pytest.raises(ConfigError) as err:
        load_config("paper", overrides=[override])
    assert err.value.key == key
    assert fragment in str(err.value)
    assert key in str(err.value)


# The step-control options removed after 0.1.0 (docs/CHANGELOG.md): every preset runs without
# them, and an old configuration that still sets one is refused, not silently ignored.
REMOVED_LOADING_KEYS = ("unbalanced_residual", "unbalanced_stagnation",
                        "unbalanced_stagnation_floor", "stall_iterations", "sliver_quality",
                        "slivers_before", "sliver_flips", "contact_geometric", "contact_lock",
                        "contact_skip_junction", "erosion_cut_bridges")


def test_an_old_config_file_with_a_removed_step_rule_is_refused_naming_the_key(tmp_path):
    path = tmp_path / "old.toml"
    path.write_text("[loading]\nn_steps = 79\nunbalanced_residual = 0.01\n")
    with pytest.raises(ConfigError) as err:
        load_config(None, path)
    assert err.value.key == "loading.unbalanced_residual"
    message = str(err.value)
    assert "loading.unbalanced_residual = 0.01" in message
    # the message lists the keys that exist, the removed one not among them
    assert "erosion_max_fraction" in message
    assert "unbalanced_residual," not in message.split("allowed:")[1]


@pytest.mark.parametrize("key", REMOVED_LOADING_KEYS)
def test_no_removed_step_rule_is_a_loading_key(key):
    with pytest.raises(ConfigError) as err:
        load_config("paper-x", overrides=[f"loading.{key}=0"])
    assert err.value.key == f"loading.{key}"
    assert not hasattr(preset("paper-x").loading, key)


def test_bad_files_and_syntax(tmp_path):
    with pytest.raises(ConfigError, match="existing TOML"):
        load_config(None, tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[packing\nseed = 1")
    with pytest.raises(ConfigError, match="valid TOML"):
        load_config(None, bad)
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("packing.seed")
    with pytest.raises(ConfigError, match="preset"):
        preset("nope")


def test_partial_toml_file_overrides_only_its_keys(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[packing]\nseed = 42\n[loading]\naxis = 'x'\n")
    cfg = load_config("small", path)
    assert cfg.packing.seed == 42 and cfg.loading.axis == "x"
    assert cfg.cell == preset("small").cell


def test_state_names():
    assert state_name(0.0) == "initial"
    assert state_name(0.0051) == "e0.0051"
    assert state_name(0.0158) == "e0.0158"


def test_small_preset_bead_count_matches_its_fraction():
    cfg = preset("small")
    p, c = cfg.packing, cfg.cell
    mean_area = math.pi * (p.r_min**2 + p.r_min * p.r_max + p.r_max**2) / 3
    assert p.n_beads * mean_area / (c.width * c.height) == pytest.approx(p.packing_fraction,
                                                                          rel=0.05)


def test_runconfig_is_frozen():
    cfg = RunConfig()
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "x"  # type: ignore[misc]


def test_the_memory_estimate_counts_the_mesh_the_waves_run_on():
    from cemgran.config import estimated_sizes

    cfg = preset("paper")
    remeshed = estimated_sizes(with_value(cfg, "probe.mesh_source", "loading"))
    own = estimated_sizes(cfg)                       # "state": on the loading meshes
    assert remeshed["wave_dofs"] < remeshed["loading_dofs"]
    assert own["wave_dofs"] == own["loading_dofs"]
    # a wave mesh finer than the loading's still counts: the mesh stage makes it
    fine = with_value(cfg, "mesh.h_wave", 0.06)
    assert estimated_sizes(fine)["wave_dofs"] > estimated_sizes(fine)["loading_dofs"]


def test_a_loading_estimated_above_its_memory_limit_is_refused(monkeypatch):
    """The paper loading (estimated from the configuration at 6.8 GiB) fits in half of a
    24-GiB machine, not in a twentieth of it: refused before any computation, naming the
    limit."""
    import cemgran.config as config

    monkeypatch.setattr(config, "machine_memory_bytes", lambda: 24 * 2.0**30)
    cfg = preset("paper")
    validate(cfg)
    with pytest.raises(ConfigError, match=r"5% of this machine's 24 GiB.*"
                       r"loading\.memory_share"):
        validate(with_value(cfg, "loading.memory_share", 0.05))
