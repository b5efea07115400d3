"""The analytic plane-strain oedometer and the loading stage's pure helpers (no FreeFEM)."""

import math
import re
from dataclasses import fields

import numpy as np
import pytest

from cemgran.config import preset, with_value
from cemgran.loading import (
    CURVE_COLUMNS,
    SolverSettings,
    damage_law,
    initial_modulus,
    latest_checkpoint,
    oedometer_analytic,
    own_bead_contacts,
    read_contact_bodies,
    read_curve,
    render_program,
    state_steps,
    template_context,
    truncate_contact_bodies,
    truncate_curve,
    yield_radius_factor,
)

B = preset("block").bonds
LAM, MU, K = B.lame_lambda, B.lame_mu, B.yield_MPa
BULK = LAM + 2 * MU / 3


def test_elastic_branch_is_p_wave_modulus_in_log_strain():
    eps = np.linspace(0, 0.04, 41)
    r = oedometer_analytic(eps, LAM, MU, K)
    np.testing.assert_allclose(r["stress"], (LAM + 2 * MU) * -np.log1p(-eps), rtol=1e-12)
    # lateral stresses: sigma_xx = sigma_zz = -lambda e
    np.testing.assert_allclose(r["sxx"], -LAM * -np.log1p(-eps), rtol=1e-12)


@pytest.mark.parametrize("vm, e_y", [("sqrt3/2", K / (2 * MU)), ("sqrt2/3", 3 * K / (4 * MU))])
def test_yield_onset_and_plateau(vm, e_y):
    r0 = oedometer_analytic([0.0], LAM, MU, K, von_mises=vm)
    assert r0["strain_yield"] == pytest.approx(1 - math.exp(-e_y), rel=1e-12)
    e = np.linspace(e_y * 1.01, e_y + 0.05, 50)
    r = oedometer_analytic(1 - np.exp(-e), LAM, MU, K, von_mises=vm)
    # perfect plasticity: the post-yield tangent is the bulk modulus
    np.testing.assert_allclose(np.diff(r["stress"]) / np.diff(e), BULK, rtol=1e-9)
    # the deviator sits on the yield circle: sigma_xx - sigma_yy = k (standard) or 3k/2 (printed)
    expected = K if vm == "sqrt3/2" else 1.5 * K
    np.testing.assert_allclose(r["sxx"] - r["syy"], expected, rtol=1e-12)
    # plastic strain rate: d eps_p / d e = 2/3 before damage
    np.testing.assert_allclose(r["eps_p"], (2 / 3) * (e - e_y), rtol=1e-6, atol=1e-12)


def test_damage_onset_and_softening_follow_the_law():
    eps = np.linspace(0, 0.2, 4001)
    r = oedometer_analytic(eps, LAM, MU, K, damage=True, eps_act=0.005, eps_max=0.185)
    first = eps[np.argmax(r["d"] > 0)]
    assert first == pytest.approx(r["strain_damage"], abs=1e-4)
    np.testing.assert_allclose(r["d"], damage_law(r["eps_p"], 0.005, 0.185, 0.8), atol=1e-12)
    plastic = r["eps_p"] > 0
    np.testing.assert_allclose(r["q"][plastic], math.sqrt(2 / 3) * K * (1 - r["d"][plastic]),
                               rtol=1e-12)
    # damage makes the curve softer than perfect plasticity
    r0 = oedometer_analytic(eps, LAM, MU, K)
    assert np.all(r["stress"][-100:] < r0["stress"][-100:] - 1.0)


def test_snap_back_is_refused():
    with pytest.raises(ValueError, match="snap-back"):
        oedometer_analytic(np.linspace(0, 0.12, 50), LAM, MU, K, damage=True,
                           eps_act=0.005, eps_max=0.05)


def test_conventions_and_damage_law():
    assert yield_radius_factor("sqrt3/2") == pytest.approx(math.sqrt(2 / 3))
    assert yield_radius_factor("sqrt2/3") == pytest.approx(math.sqrt(3 / 2))
    with pytest.raises(ValueError, match="von_mises"):
        yield_radius_factor("sqrt3")
    d = damage_law([0.0, 0.02, 0.11, 0.2, 0.5], 0.02, 0.2, 0.8)
    np.testing.assert_allclose(d, [0, 0, 0.4, 0.8, 0.8])


def test_state_steps_nearest_and_distinct():
    cfg = preset("small")
    steps = state_steps(cfg)
    inc = cfg.loading.final_strain / cfg.loading.n_steps
    for step, _name, s in steps:
        assert abs(step * inc - s) <= inc / 2 + 1e-15
    assert steps[0] == (0, "initial", 0.0)
    bad = with_value(cfg, "loading.states", (0.0, 0.0040, 0.0041))
    with pytest.raises(ValueError, match="same load step"):
        state_steps(bad)


def test_curve_parsing_dedupes_and_truncates(tmp_path):
    p = tmp_path / "curve.txt"
    def row(step, s):
        return " ".join([str(step), str(step * 1e-3), str(s)] + ["0"] * (len(CURVE_COLUMNS) - 3))

    p.write_text("# header\n" + "\n".join([row(1, 5.0), row(2, 9.0), row(2, 10.0), row(3, 15.0),
                                            "4 0.004 1"]) + "\n")
    c = read_curve(p)
    np.testing.assert_array_equal(c["step"], [1, 2, 3])
    np.testing.assert_array_equal(c["stress"], [5.0, 10.0, 15.0])
    truncate_curve(p, 2)
    np.testing.assert_array_equal(read_curve(p)["step"], [1, 2])


def test_curve_rows_of_older_programs_still_read(tmp_path):
    """Rows written before the body contacts were counted (two columns fewer) and before
    the eroded area was (one fewer) read with NaN for what they lack."""
    p = tmp_path / "curve.txt"
    n = len(CURVE_COLUMNS)
    assert CURVE_COLUMNS[-2:] == ("body_contacts", "eroded_area")
    oldest = " ".join(["1", "0.001", "5.0"] + ["0"] * (n - 5))
    older = " ".join(["2", "0.002", "9.0"] + ["0"] * (n - 5) + ["3"])
    new = " ".join(["3", "0.003", "9.5"] + ["0"] * (n - 5) + ["4", "2.5e-06"])
    p.write_text("# header\n" + "\n".join([oldest, older, new]) + "\n")
    c = read_curve(p)
    np.testing.assert_array_equal(c["step"], [1, 2, 3])
    assert np.isnan(c["body_contacts"][0]) and list(c["body_contacts"][1:]) == [3, 4]
    assert np.isnan(c["eroded_area"][:2]).all() and c["eroded_area"][2] == 2.5e-06


def test_latest_checkpoint_ignores_incomplete(tmp_path):
    for step, complete in ((5, True), (10, True), (15, False)):
        d = tmp_path / "ckpt" / f"step_{step}"
        d.mkdir(parents=True)
        (d / "mesh.msh").write_text("x")
        (d / "state.txt").write_text("data\nEND\n" if complete else "data\n")
    assert latest_checkpoint(tmp_path) == 10


def test_initial_modulus_through_origin():
    e = np.linspace(1e-4, 2e-3, 20)
    s = 12600.0 * e
    s[10:] = s[10] + 1000 * (e[10:] - e[10])
    n_pl = (np.arange(20) >= 10).astype(float)
    assert initial_modulus(e, s, n_pl) == pytest.approx(12600.0, rel=1e-12)


def _write_state_fields(path, vertices, triangles, regions, bonds):
    """A ``fields.txt`` as the loading program writes it: zero fields, the per-bond rows
    (∫d, max εp, max d) given."""
    lines = ["strain 0.0154 d_int 0 d_int_clipped 0",
             f"nv {len(vertices)} nt {len(triangles)} nbonds {len(bonds)}"]
    lines += [f"{x} {y} 0" for x, y in vertices]
    lines += [f"{a} {b} {c} {r}" for (a, b, c), r in zip(triangles, regions)]
    lines.append(f"dof {3 * len(triangles)}")
    lines += ["0 0 0 0 0 0"] * (3 * len(triangles))
    lines.append("bonds")
    lines += [" ".join(str(v) for v in row) for row in bonds]
    lines.append("END")
    path.write_text("\n".join(lines) + "\n")


def test_explain_stop_names_the_crushed_bond_its_beads_and_its_state(tmp_path):
    import h5py

    from cemgran.loading import explain_stop

    pk = tmp_path / "packing.h5"
    with h5py.File(pk, "w") as f:
        f["beads/radius"] = np.array([0.3, 0.4, 0.5])
        f["bonds/pair"] = np.array([[0, 1], [1, 2]])
        f["bonds/length"] = np.array([0.02, 0.0125])
        f["bonds/area"] = np.array([0.01, 0.02])
    line = ("ERROR step=41 strain=0.008 residual=1e-07 distorted mesh region=100002 at=(1,2)"
            " area=-1e-07 of 1e-06")
    got = explain_stop(line, pk)
    assert got.startswith(line)
    assert ("the triangle the move inverts is in bond 1, between beads 1 and 2, initial gap "
            "12.5 µm]") in got
    assert "bead 2" in explain_stop(line.replace("100002", "3"), pk)
    # A stop on a residual names where it is largest; the stop state says how the bond
    # looks: two triangles of 0.1 x 0.15 mm (0.015 mm2 of the packed 0.02), a bead's
    # triangle apart.
    state = tmp_path / "fields.txt"
    _write_state_fields(state, [(0, 0), (0.1, 0), (0.1, 0.15), (0, 0.15), (1, 1)],
                        [(0, 1, 2), (0, 2, 3), (1, 4, 2)], [100002, 100002, 2],
                        [(0.0, 0.1, 0.0), (0.004, 12.5, 0.8)])
    residual = "ERROR step=78 strain=0.0154 residual=0.00146 cuts=7 region=100002 at=(0.05,0.1)"
    got = explain_stop(residual, pk, state)
    assert ("[the residual is largest in bond 1, between beads 1 and 2, initial gap 12.5 µm; "
            "at the stop its cement covers 75 % of its packed area, εp reaches 12.5 and "
            "d 0.80]") in got
    # an unreadable state leaves its part out
    (tmp_path / "cut.txt").write_text(state.read_text().replace("END", ""))
    assert explain_stop(residual, pk, tmp_path / "cut.txt").endswith("12.5 µm]")
    # Nothing to add: no region, an unknown tag, or no packing file.
    assert explain_stop("ERROR step=3 cuts=7", pk) == "ERROR step=3 cuts=7"
    unknown = line.replace("100002", "100009")
    assert explain_stop(unknown, pk) == unknown
    assert explain_stop(line, tmp_path / "missing.h5") == line


def test_program_options_are_checked_and_reach_the_program(tmp_path):
    cfg = preset("small")
    ctx = template_context(cfg, tmp_path, contact_max_depth=5e-4)
    assert ctx["contact_max_depth"] == 5e-4
    assert template_context(cfg, tmp_path)["contact_max_depth"] == 0.0
    for bad in (-1e-4, 0.02):
        with pytest.raises(ValueError, match="contact_max_depth"):
            template_context(cfg, tmp_path, contact_max_depth=bad)
    ctx = template_context(cfg, tmp_path, contact_predict_passes=2)
    assert ctx["contact_predict_passes"] == 2
    assert template_context(cfg, tmp_path)["contact_predict_passes"] == 4
    for bad in (-1, 11, 1.5):
        with pytest.raises(ValueError, match="contact_predict_passes"):
            template_context(cfg, tmp_path, contact_predict_passes=bad)
    prog, _ = render_program(cfg, tmp_path, contact_predict_passes=3)
    text = prog.read_text()
    assert 'contactPredictPasses = getARGV("-contact-predict", 3);' in text


REMOVED_PROGRAM_OPTIONS = ("-unbalanced-residual", "-unbalanced-stagnation", "-sliver-quality",
                           "-slivers-before", "-sliver-flips", "-stall-iterations",
                           "-contact-geometric", "-contact-lock", "-contact-skip-junction",
                           "-erosion-cut-bridges")


@pytest.mark.parametrize("name", ["small", "paper", "paper-x", "block"])
def test_every_preset_renders_one_step_control_without_path_specific_rules(tmp_path, name):
    """The loading program of every preset halves, re-meshes and erodes by the same rules:
    no option of a rule that commits a step unbalanced, cuts a stalled increment early,
    mends or erodes slivers, locks or thins the contact pairs or retries a crushed move."""
    text = render_program(preset(name), tmp_path)[0].read_text()
    for opt in REMOVED_PROGRAM_OPTIONS:
        assert opt not in text, opt
    for name_ in ("crushLevel", "include \"flip.idp\"", "contact_lock_hooks.idp", "duKeep"):
        assert name_ not in text, name_
    # what stays: halving to max_cuts, the erosion safeguard with its cap, the contact
    assert "int maxCuts = 6;" in text
    assert "real erodeMaxFraction = 0.001;" in text
    assert 'include "erosion.idp"' in text and 'include "contact.idp"' in text
    for removed in ("sliver_quality", "contact_geometric", "fail_after_crush"):
        with pytest.raises(TypeError, match=removed):
            template_context(preset(name), tmp_path, **{removed: 0})


def test_the_contact_pairs_of_bodies_are_counted_once_from_their_first_step(tmp_path):
    """contact_bodies.txt as a resumed run leaves it: each attempt writes the pairs it meets
    anew (the second from its checkpoint at step 10), a kill cuts a line. Each pair counts
    once, from its first step; the lines past the curve's last step do not count."""
    path = tmp_path / "contact_bodies.txt"
    path.write_text("3 7 100012\n8 7 12\n12 100012 7\n"     # first attempt
                    "11 7 12\n12 7 100012\n15 3 100400\n17 4")  # resumed; cut line
    got = read_contact_bodies(path, last_step=16)
    np.testing.assert_array_equal(got, [[3, 7, 100012], [8, 7, 12], [15, 3, 100400]])
    assert read_contact_bodies(path, last_step=5).tolist() == [[3, 7, 100012]]
    assert read_contact_bodies(tmp_path / "none.txt", 10).shape == (0, 3)
    # before a resume from step 10: the lines of the steps after it go
    truncate_contact_bodies(path, 10)
    assert path.read_text() == "3 7 100012\n8 7 12\n"


def test_a_bond_against_its_own_bead_is_told_from_a_contact_through_the_packing():
    """Bond 100002 joins beads 3 and 5 (0-based 2 and 4): its contacts with beads 3 and 5
    are its own, with bead 4 a third bead's; bead against bead and bond against bond are
    neither, and neither is a tag past the packing's bonds."""
    pairs = np.array([[0, 1], [2, 4]])
    rows = np.array([[1, 3, 100002], [2, 100002, 5], [3, 4, 100002], [4, 3, 5],
                     [5, 100001, 100002], [6, 1, 100001], [7, 3, 100009]])
    assert own_bead_contacts(rows, pairs, 100001) == 3         # 3-100002, 5-100002, 1-100001
    assert own_bead_contacts(rows[:, 1:], pairs, 100001) == 3  # contact/bodies' two columns
    assert own_bead_contacts(rows[2:5], pairs, 100001) == 0
    assert own_bead_contacts(np.zeros((0, 2)), pairs, 100001) == 0


def test_the_step_control_library_ships_beside_the_program(tmp_path):
    """The load-step loop composes the macros of edp/stepcontrol.idp: the program includes
    it and the rendered loading/ directory holds it, with the algorithm in its header."""
    prog, _ = render_program(preset("small"), tmp_path)
    text = prog.read_text()
    assert 'include "stepcontrol.idp"' in text
    loop = text[text.index("for (int step = "):text.index('cout << "TIMING')]
    for name in ("StartStep", "PredictIncrement", "SolveIncrement", "CutIncrement",
                 "CheckMove", "HandleDistortedMove", "AcceptIncrement", "EndOfStep"):
        assert name in loop, name
    library = (prog.parent / "stepcontrol.idp").read_text()
    for name in ("StartStep", "PredictIncrement", "CutIncrement", "CheckMove",
                 "HandleDistortedMove", "AcceptIncrement", "EndOfStep", "RunCounts",
                 "WriteCurveRow", "StopIfTooManyCuts", "CycleDepth", "CycleStepSchedule"):
        assert f"macro {name}(" in library, name
    # the redo of an increment stays in the loop: no macro of the library continues it
    assert "continue" not in "\n".join(ln.split("//")[0] for ln in library.splitlines())


def test_every_loading_setting_has_one_source(tmp_path):
    """The template context holds every scalar field of the ``loading`` section and every
    solver setting under its own name; the program's command-line options are the
    settings that declare one, each with the rendered default."""
    cfg = preset("small")
    ctx = template_context(cfg, tmp_path)
    for f in fields(cfg.loading):
        value = getattr(cfg.loading, f.name)
        if isinstance(value, (bool, int, float, str)):
            assert ctx[f.name] == value, f.name
    defaults = SolverSettings()
    for f in fields(SolverSettings):
        assert ctx[f.name] == getattr(defaults, f.name), f.name
    flags = [flag for _, _, flag, _ in ctx["program_options"]]
    assert flags == ["-contact-max-depth", "-contact-predict", "-tangent-plugin"]
    text = render_program(cfg, tmp_path, tangent_plugin=False)[0].read_text()
    assert 'tangentPlugin = getARGV("-tangent-plugin", 0);' in text
    assert set(re.findall(r'getARGV\("(-[a-z-]+)"', text)) == {"-restart", *flags}
    # a real setting given as an integer is still a FreeFEM real
    assert SolverSettings(penalty_factor=100).penalty_factor == 100.0
