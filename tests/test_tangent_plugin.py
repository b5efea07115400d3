"""The project's FreeFEM plugin ``edp/plugin/cemgran_tangent.cpp``: the loading's tangent
refilled in place, its displacement gradient and its internal force.

``edp/verify_tangent.edp`` checks the plugin's int2d against FreeFEM's varf of the same
density with coefficient fields that vary inside the triangles, the boundary terms
added, the entries' order kept for MUMPSREUSE, refused stale positions, the topology
signature, and the gradient and internal force against FreeFEM's interpolation and
linear form. The loading is then run both ways on the squeezed bond: through four
erosions (new topologies), and with body contacts.
"""

import shutil

import h5py
import numpy as np
import pytest
from test_loading_stage import squeezed_bond_case, with_value

from cemgran.freefem import EDP_DIR, run, write_pref
from cemgran.loading import LoadingIncomplete, load_stage

pytestmark = [pytest.mark.freefem,
              pytest.mark.skipif(shutil.which("FreeFem++") is None,
                                 reason="FreeFem++ is not installed")]


@pytest.fixture(scope="module")
def checks(tmp_path_factory):
    d = tmp_path_factory.mktemp("tangent")
    for name in ("verify_tangent.edp", "tangent.idp", "mesh_file.idp"):
        shutil.copy(EDP_DIR / name, d / name)
    write_pref(d)
    run(d / "verify_tangent.edp", args=["-out", "out.txt"], timeout=300)
    out = {}
    for line in (d / "out.txt").read_text().splitlines():
        name, value = line.split()
        out[name] = float(value)
    return out


def test_the_refilled_matrix_is_the_varfs(checks):
    assert checks["missing"] == 0
    assert checks["written"] == 144 * checks["nt"]
    assert checks["added"] > 0
    assert checks["assemble_err"] < 1e-13
    assert checks["product_err"] < 1e-12
    # after movemesh: the same positions, the values of the new shape
    assert checks["moved_written"] == 144 * checks["nt"]
    assert checks["moved_err"] < 1e-13


def test_the_refilled_matrix_factorises_without_a_new_analysis(checks):
    assert checks["analyses_refill"] == 0
    assert checks["solve_err"] < 1e-7      # MUMPS against MUMPS_seq on a random tangent
    assert checks["moved_solve_err"] < 1e-7    # the new values, not the old factors


def test_positions_and_entries_that_do_not_fit_are_refused(checks):
    assert checks["stale"] == -1
    assert checks["add_missing"] == -1
    assert checks["same_signature"] == 1       # movemesh keeps the topology
    assert checks["other_signature"] == 1      # a split mesh does not


def test_the_gradient_and_the_internal_force_are_freefems(checks):
    # P1dc's dofs sit at the vertices shrunk by 1 % towards the centroid: a plugin that
    # took them at the vertices was off by 5e-4 and 2e-4 here
    assert checks["grad_err"] < 1e-12
    assert checks["internal_err"] < 1e-13


def _load_both_ways(tmp_path, final_strain=None, **options):
    """The squeezed bond loaded with the plugin's tangent and with FreeFEM's varf; with
    ``final_strain``, to that strain at the case's 0.1 % a step instead of to 3 %."""
    runs = {}
    for name, plugin in (("plugin", True), ("varf", False)):
        d = tmp_path / name
        d.mkdir()
        cfg = with_value(squeezed_bond_case(d), "loading.erosion_max_fraction", 0.05)
        if final_strain is not None:
            for key, value in (("loading.final_strain", final_strain),
                               ("loading.n_steps", round(final_strain / 0.001)),
                               ("loading.states", (0.0, final_strain))):
                cfg = with_value(cfg, key, value)
        try:
            path = load_stage(cfg, d, tangent_plugin=plugin, **options)
        except LoadingIncomplete as stop:   # both ways stop alike: the curves to the stop
            path = stop.path
        with h5py.File(path) as f:
            runs[name] = {"stress": f["curve/stress"][:], "completed": f.attrs["completed"],
                          "contacts": f["curve/body_contacts"][:],
                          **{k: int(f.attrs[f"program_{k}"]) for k in
                             ("eroded", "tangent_refills", "tangent_varfs",
                              "factorisations", "wall_contact_terms")}}
        runs[name]["checkpoints"] = cfg.loading.n_steps // cfg.loading.checkpoint_every
    return runs["plugin"], runs["varf"]


def test_the_loading_gives_the_same_curve_through_erosions(tmp_path):
    """The squeezed bond eroded (each erosion a new topology, so a new varf): the plugin's
    curve is FreeFEM's forms' to round-off, with the same factorisations, every one after
    the first of a topology a refill. Loaded to 2.6 %, past the erosion at 2.108 % and
    before the halvings of the squeezed rim from 2.7 % on, where round-off decides how
    many factorisations a step's stop takes."""
    p, v = _load_both_ways(tmp_path, final_strain=0.026, body_contact=False)
    assert p["completed"] and v["completed"]
    assert p["eroded"] > 0 and p["eroded"] == v["eroded"]
    np.testing.assert_allclose(p["stress"], v["stress"], rtol=1e-10, atol=1e-10)
    assert p["factorisations"] == v["factorisations"]
    assert v["tangent_refills"] == 0 and v["tangent_varfs"] == v["factorisations"]
    # one varf for the initial mesh, one per erosion event at most, one per checkpoint
    assert 2 <= p["tangent_varfs"] <= 1 + p["eroded"] + p["checkpoints"]
    assert p["tangent_refills"] + p["tangent_varfs"] == p["factorisations"]


@pytest.mark.slow      # two loadings with body contacts: about 1.5 min on one core
def test_the_loading_gives_the_same_curve_with_body_contacts(tmp_path):
    """With the body contact the same bond comes into contact with the bead at step 6, a
    threshold that a tangent evaluated with the wrong P1dc basis crossed a step later
    (the curves then 1 % apart); the pairs' stiffness is added to the refilled matrix.
    Its free surface also passes a wall (measured: 5 refills with the wall contacts'
    int1d, the rest without it)."""
    p, v = _load_both_ways(tmp_path)
    assert p["contacts"].max() > 0
    assert 0 < p["wall_contact_terms"] < p["tangent_refills"]
    np.testing.assert_array_equal(p["contacts"], v["contacts"])
    np.testing.assert_allclose(p["stress"], v["stress"], rtol=1e-10, atol=1e-10)
    assert p["completed"] == v["completed"]
    # the same factorisations; in a step that stops (measured: at 2.238 %, its halvings
    # not converging) round-off can end an attempt an iteration sooner (428 against 430)
    assert abs(p["factorisations"] - v["factorisations"]) <= (
        0 if p["completed"] else 0.01 * v["factorisations"])
    assert p["tangent_refills"] > 10 * p["tangent_varfs"]
