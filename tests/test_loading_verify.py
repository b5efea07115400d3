"""FreeFEM verification programs of the loading stage against analytic solutions.

``edp/verify_oedometer.edp``: a homogeneous plane-strain oedometer of bond material;
``edp/verify_objectivity.edp``: a pre-stressed block rotated rigidly in many steps;
``edp/verify_ale.edp``: the ALE mesh increment on a bead | bond | bead strip;
``edp/verify_contact.edp``: two blocks pressed together through the body-to-body contact;
``edp/verify_contact_search.edp``: the contact search's pairs on a displaced packing mesh;
``edp/verify_contact_vertex.edp``: a wedge's tip in an L's reflex corner;
``edp/verify_mesh_file.edp``: meshes savemesh refuses or truncates, written and read back exactly;
``edp/verify_transfer.edp``: the re-mesh transfer's L2 projection against interpolation;
``edp/verify_surface_size.edp``: the re-mesh's size at the free surface it keeps;
``edp/verify_erosion.edp``: the erosion of crushed cement on a bead | bond | bead strip.
"""

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from cemgran.config import preset
from cemgran.freefem import EDP_DIR, FreeFemError, run, write_pref
from cemgran.loading import oedometer_analytic

DATA = Path(__file__).parent / "data"

pytestmark = pytest.mark.freefem
if shutil.which("FreeFem++") is None:
    pytest.skip("FreeFem++ is not installed", allow_module_level=True)

B = preset("block").bonds
LAM, MU, K = B.lame_lambda, B.lame_mu, B.yield_MPa
M, BULK = LAM + 2 * MU, LAM + 2 * MU / 3


def _program(tmp_path, name):
    for f in EDP_DIR.glob("*.idp"):
        shutil.copy(f, tmp_path / f.name)
    shutil.copy(EDP_DIR / name, tmp_path / name)
    write_pref(tmp_path)
    return tmp_path / name


def oedometer(tmp_path, **args):
    prog = _program(tmp_path, "verify_oedometer.edp")
    argv = []
    for k, v in args.items():
        argv += [f"-{k}", str(v)]
    run(prog, args=argv + ["-out", "oedo.txt"], timeout=120)
    a = np.loadtxt(tmp_path / "oedo.txt")
    cols = ("step", "strain", "log_strain", "stress", "sxx", "syy", "szz", "sxy", "eps_p", "d",
            "iters", "residual")
    return {c: a[:, i] for i, c in enumerate(cols)}


@pytest.fixture(scope="module")
def perfect(tmp_path_factory):
    return oedometer(tmp_path_factory.mktemp("oedo"), emax=0.08, steps=80, nx=2, ny=1)


def test_elastic_slope_is_lambda_plus_2mu(perfect):
    el = (perfect["strain"] > 0) & (perfect["strain"] <= 0.008)
    # engineering strain: within 0.5 % (the curvature of the log strain is eps/2)
    np.testing.assert_allclose(perfect["stress"][el] / perfect["strain"][el], M, rtol=5e-3)
    # log strain (what the Jaumann integration follows; midpoint rule error O(de^2))
    np.testing.assert_allclose(perfect["stress"][el] / perfect["log_strain"][el], M, rtol=1e-6)


def test_yield_onset_plateau_and_bulk_tangent(perfect):
    r = oedometer_analytic(perfect["strain"], LAM, MU, K)
    first = perfect["strain"][np.argmax(perfect["eps_p"] > 0)]
    inc = perfect["strain"][1]
    assert r["strain_yield"] <= first < r["strain_yield"] + inc
    np.testing.assert_allclose(perfect["stress"], r["stress"], rtol=1e-2, atol=1e-9)
    pl = perfect["eps_p"] > 0
    # deviator held at the yield limit: sigma_xx - sigma_yy = k (standard von Mises)
    np.testing.assert_allclose((perfect["sxx"] - perfect["syy"])[pl], K, rtol=1e-2)
    tangent = np.diff(perfect["stress"][pl]) / np.diff(perfect["log_strain"][pl])
    np.testing.assert_allclose(tangent, BULK, rtol=1e-2)
    np.testing.assert_allclose(perfect["eps_p"], r["eps_p"], rtol=1e-2, atol=2e-5)


def test_printed_von_mises_yields_later(tmp_path):
    out = oedometer(tmp_path, emax=0.1, steps=50, nx=2, ny=1, vm=0)
    r = oedometer_analytic(out["strain"], LAM, MU, K, von_mises="sqrt2/3")
    assert r["strain_yield"] == pytest.approx(1 - math.exp(-3 * K / (4 * MU)))
    first = out["strain"][np.argmax(out["eps_p"] > 0)]
    assert r["strain_yield"] <= first < r["strain_yield"] + out["strain"][1]
    np.testing.assert_allclose(out["stress"], r["stress"], rtol=1e-2, atol=1e-9)
    pl = out["eps_p"] > 0
    np.testing.assert_allclose((out["sxx"] - out["syy"])[pl], 1.5 * K, rtol=1e-2)


def test_viscous_regularisation_holds_the_steady_overstress(tmp_path):
    eta = 5.0
    out = oedometer(tmp_path, emax=0.09, steps=90, nx=2, ny=1, visc=eta)
    ref = oedometer(tmp_path, emax=0.09, steps=90, nx=2, ny=1, visc=0)
    # elastic range untouched
    el = out["eps_p"] == 0
    np.testing.assert_allclose(out["stress"][el], ref["stress"][el], rtol=1e-12)
    # steady flow (the transient decays over e ~ eta / 2 mu ~ 0.002 after yield at 0.05):
    # |s| - R = eta dgamma/d strain_macro, dgamma/de = sqrt(2/3), de/d strain = l0 / l
    late = out["strain"] >= 0.07
    overstress = eta / (1 - out["strain"][late])
    np.testing.assert_allclose((out["sxx"] - out["syy"])[late], K + overstress, rtol=1e-3)
    # and the plastic flow is slower than without viscosity by the share of the overstress
    assert 0 < out["eps_p"][-1] < ref["eps_p"][-1]


def test_damage_follows_the_law(tmp_path):
    law = dict(eps_act=0.005, eps_max=0.185, d_max=0.8)
    out = oedometer(tmp_path, emax=0.12, steps=240, nx=2, ny=1, damage=1, epsact=0.005,
                    epsmax=0.185, dmax=0.8)
    r = oedometer_analytic(out["strain"], LAM, MU, K, damage=True, **law)
    first = out["strain"][np.argmax(out["d"] > 0)]
    inc = out["strain"][1]
    assert r["strain_damage"] - inc <= first <= r["strain_damage"] + inc
    np.testing.assert_allclose(out["stress"], r["stress"], rtol=1e-2, atol=1e-9)
    late = out["d"] > 0.05
    np.testing.assert_allclose(out["d"][late], r["d"][late], rtol=2e-2)
    # explicit damage: the deviator follows k (1 - d) with d of the previous step
    d_prev = np.concatenate([[0.0], out["d"][:-1]])
    pl = out["eps_p"] > 0
    np.testing.assert_allclose((out["sxx"] - out["syy"])[pl], K * (1 - d_prev[pl]), rtol=1e-6)


def test_elastic_iteration_gives_the_same_curve(tmp_path):
    a = oedometer(tmp_path, emax=0.07, steps=35, nx=2, ny=1, tangent=1)
    b = oedometer(tmp_path, emax=0.07, steps=35, nx=2, ny=1, tangent=0)
    np.testing.assert_allclose(a["stress"], b["stress"], rtol=1e-7)


def test_objectivity_under_large_rigid_rotation(tmp_path):
    prog = _program(tmp_path, "verify_objectivity.edp")
    run(prog, args=["-angle", "120", "-steps", "240", "-out", "obj.txt"], timeout=120)
    rows = {}
    for line in (tmp_path / "obj.txt").read_text().splitlines()[1:]:
        name, a, b = line.split()
        rows[name] = (float(a), float(b))
    for name in ("trace", "sigma1", "sigma2", "szz", "von_mises", "inplane_shear_radius"):
        a, b = rows[name]
        assert b == pytest.approx(a, rel=1e-3), name
    assert rows["max_tensor_error"][1] < 1e-3 * 60
    assert rows["eps_p_max"][1] == 0.0
    assert rows["area"][1] == pytest.approx(2.0, rel=1e-9)


def test_ale_mesh_increment_is_lagrangian_outside_the_bonds_and_harmonic_inside(tmp_path):
    prog = _program(tmp_path, "verify_ale.edp")
    run(prog, args=["-out", "ale.txt"], timeout=60)
    got = dict(ln.split() for ln in (tmp_path / "ale.txt").read_text().splitlines())
    got = {k: float(v) for k, v in got.items()}
    assert got["affine_err"] < 1e-12      # an affine motion is kept exactly
    assert got["lagr_err"] < 1e-12        # beads, walls, interfaces follow the material
    assert got["harm_res"] < 1e-9         # discrete-harmonic inside the bond
    assert got["smoothed"] > 1e-5         # and it did differ from the material motion there
    # WorstTriangle: with no move, the smallest triangle and its own area ...
    assert got["still_area_change"] == 0.0
    assert got["still_is_smallest"] < 1e-12
    # ... and for a bond vertex pushed through the interface, an inverted bond triangle
    # holding that vertex, whose centroid lies in the bond (0.8 < x < 1.2).
    assert got["crush_has_vertex"] == 1
    assert got["crush_region"] == 100001
    assert got["crush_area"] < 0
    assert 0.8 < got["crush_x"] < 1.2 and 0 < got["crush_y"] < 1


# The error is the contact's compliance on non-matching meshes (each face's pair forces
# reach the other face's P2 nodes linearly, not as consistent nodal forces): at the last
# step -3.3 % and -0.84 % with the linear penalty, -3.6 % and -0.84 % with the force
# rounded off over 0.25 um (which is about 3 times softer at these pressures).
@pytest.mark.parametrize("n, rtol, band", [(4, 0.04, 0.0), (16, 0.01, 0.0),
                                           (4, 0.04, 2.5e-4), (16, 0.01, 2.5e-4)])
def test_contact_carries_the_oedometric_stress_across_non_matching_meshes(tmp_path, n, rtol,
                                                                          band):
    prog = _program(tmp_path, "verify_contact.edp")
    run(prog, args=["-n", str(n), "-band", str(band), "-out", "contact.txt"], timeout=120)
    lines = (tmp_path / "contact.txt").read_text().splitlines()
    head = lines[0].split()[1:]
    par = {head[i]: float(head[i + 1]) for i in range(0, len(head), 2)}
    assert par["band"] == band
    a = np.loadtxt(lines[2:], ndmin=2)
    delta, lower, upper, pairs = a[:, 1], -a[:, 2], -a[:, 3], a[:, 4]
    # the lower block carries what the upper one does: the master side gets the reaction
    np.testing.assert_allclose(lower, upper, rtol=1e-6)
    # sigma = M (delta - g0 + c - e) / 2H, c the clearance the contact keeps between the
    # surfaces and e the penalty's overlap where the pairs carry sigma
    np.testing.assert_allclose(lower, contact_stress(par, delta), rtol=rtol)
    # every node of both contact faces (vertices and P2 midpoints) is active at the end
    nl, nu = n, (7 * n) // 4
    assert pairs[-1] == (2 * nl + 1) + (2 * nu + 1)
    assert (a[:, 5] <= 13).all()                 # Newton iterations per step (tolerance 1e-10)
    # the candidate pairs' entries stay in the tangent, zeros while a pair is open, so its
    # pattern and the MUMPS analysis outlast the changes of the active set: with n = 4,
    # measured 2 analyses in 9 factorisations (8 when only the active pairs had entries)
    assert a[-1, 10] <= 2


def penalty_overlap(par, sigma):
    """The overlap e of two faces pressed with sigma under the contact's force law, F =
    kPen l e beyond the band b, kPen l (e + b)^2 / 4b within it (edp/contact.idp): both
    faces' nodes are slaves there, so each carries sigma / 2."""
    b, f = par["band"], sigma / (2 * par["kPen"])
    return np.where(f >= b, f, -b + 2 * np.sqrt(b * np.maximum(f, 0.0)))


def contact_stress(par, delta):
    """The oedometric stress of the two blocks: 2H sigma / M = delta - g0 + c - e(sigma)."""
    from scipy.optimize import brentq

    def balance(sigma, d):
        return 2 * par["H"] * sigma / par["M"] - (d - par["g0"] + par["clearance"]
                                                  - penalty_overlap(par, sigma))
    return np.array([brentq(balance, 0.0, par["M"], args=(d,)) for d in np.atleast_1d(delta)])


def _contact_rows(path):
    lines = path.read_text().splitlines()
    head = lines[0].split()[1:]
    par = {head[i]: float(head[i + 1]) for i in range(0, len(head), 2)}
    return par, np.loadtxt(lines[2:], ndmin=2)


def test_contact_searches_again_when_the_surfaces_close_in_from_beyond_its_reach(tmp_path):
    # The gap (15 um) is wider than the search distance (10 um) when the step starts and
    # the first guess moves only the wall: the pairs exist only if the contact searches
    # again once the iterations have moved the upper block down (20 um in one step).
    # Without that, the upper block passes 5 um into the lower one and carries nothing.
    prog = _program(tmp_path, "verify_contact.edp")
    run(prog, args=["-n", "4", "-g0", "0.015", "-delta", "0.02", "-steps", "1",
                    "-rigid", "0", "-out", "contact.txt"], timeout=120)
    par, a = _contact_rows(tmp_path / "contact.txt")
    delta, lower, upper, pairs, iters = a[0, 1], -a[0, 2], -a[0, 3], a[0, 4], a[0, 5]
    searches = a[0, 7]
    assert searches >= 2
    assert pairs > 0
    np.testing.assert_allclose([lower, upper], contact_stress(par, delta)[0], rtol=0.03)
    assert iters <= 12


def brute_force_pairs(nodes, segments, delta, tol):
    """The pairs the contact search should find: for every contact node, of each of the two
    nearest other bodies within ``delta``, its nearest segment (the first of equals, in the
    segments' order), with whether the node projects onto the segment (edp/contact.idp)."""
    xy = {int(r[0]): (r[1], r[2]) for r in nodes}
    pa, pb, body = (segments[:, i].astype(int) for i in range(3))
    ax, ay = np.array([xy[a] for a in pa]).T
    bx, by = np.array([xy[b] for b in pb]).T
    tx, ty = bx - ax, by - ay
    pairs = set()
    for s, x, y, b1, b2 in nodes:
        s = int(s)
        xi0 = ((x - ax) * tx + (y - ay) * ty) / (tx * tx + ty * ty)
        xi = np.clip(xi0, 0.0, 1.0)
        gap = np.sqrt((x - ax - xi * tx) ** 2 + (y - ay - xi * ty) ** 2)
        ok = (pa != s) & (pb != s) & (body != b1) & (body != b2) & (gap < delta)
        nearest = {}
        for g in np.flatnonzero(ok):
            if body[g] not in nearest or gap[g] < gap[nearest[body[g]]]:
                nearest[body[g]] = g
        for g in sorted(nearest.values(), key=lambda g: gap[g])[:2]:
            pairs.add((s, int(g), int(-tol <= xi0[g] <= 1 + tol)))
    return pairs


def test_the_contact_search_finds_the_pairs_a_brute_force_search_finds(tmp_path):
    # The search (a grid of cells, loops written for FreeFEM's cost of a braced block) on
    # the small preset's packing mesh displaced by a field of 30 um (wavelengths of
    # 0.15-0.2 mm), against every node of a free surface tried with every segment of the
    # other bodies, in numpy.
    from cemgran.meshing import mesh_stage
    from cemgran.packing import pack_stage

    # With -wild 1 a node is also thrown across a grid ten times the cell (603 x 303 cells
    # of 0.1 mm), as a diverging Newton iterate throws one: its two segments' boxes then
    # cover the whole grid. When every segment looped over the largest box, this search
    # took the grid's cells times the segments (about 1e9 steps: past the time limit).
    cfg = preset("small")
    pack_stage(cfg, tmp_path)
    mesh_stage(cfg, tmp_path)
    prog = _program(tmp_path, "verify_contact_search.edp")
    for wild in (0, 1):
        out = f"search{wild}.txt"
        scale = 10 if wild else 1
        run(prog, args=["-mesh", str(tmp_path / "mesh" / "loading.msh"), "-amp", "0.03",
                        "-width", str(scale * cfg.cell.width),
                        "-height", str(scale * cfg.cell.height),
                        "-wild", str(wild), "-out", out], timeout=120)
        lines = (tmp_path / out).read_text().splitlines()
        head = lines[0].split()
        par = {head[i]: float(head[i + 1]) for i in range(0, len(head), 2)}
        n_nodes, n_seg, n_pairs = int(par["nodes"]), int(par["segments"]), int(par["pairs"])
        assert len(lines) == 1 + n_nodes + n_seg + n_pairs
        nodes = np.loadtxt(lines[1:1 + n_nodes], ndmin=2)
        segments = np.loadtxt(lines[1 + n_nodes:1 + n_nodes + n_seg], ndmin=2)
        pairs = np.loadtxt(lines[1 + n_nodes + n_seg:], ndmin=2, dtype=int)
        if wild:
            assert np.abs(nodes[:, 1]).max() > 5 * cfg.cell.width   # the node is thrown
        # the displacement brings many surfaces close (measured 123 pairs)
        assert n_pairs > 100
        found = {tuple(int(v) for v in r) for r in pairs}
        assert len(found) == n_pairs
        assert found == brute_force_pairs(nodes, segments, par["delta"], par["tol"])


def _key_values(words):
    return {words[i]: float(words[i + 1]) for i in range(0, len(words) - 1, 2)}


def _vertex_program(tmp_path):
    """Run verify_contact_vertex.edp: its header, cases and their active pairs."""
    prog = _program(tmp_path, "verify_contact_vertex.edp")
    run(prog, args=["-out", "vertex.txt"], timeout=60)
    lines = (tmp_path / "vertex.txt").read_text().splitlines()
    head = _key_values(lines[0].split())
    cases, pairs = [], []
    for ln in lines[1:]:
        w = ln.split()
        if w[0] == "case":
            cases.append(_key_values(w[2:]))
            pairs.append([])
        else:
            pairs[-1].append(_key_values(w[1:]))
    return head, cases, pairs


def test_the_pairs_stiffness_is_the_derivative_of_their_forces(tmp_path):
    # KcV against central differences of the pairs' forces along a field that moves every
    # node differently, at a vertex pair (cases 0 and 4) and an ordinary pair (case 2).
    # The tangent of a frozen normal and projection, kPen l_s c c^T alone, misses the
    # segment's turn and the node's slide: 30 %, 74 % and 12 times off on these three.
    _, cases, _ = _vertex_program(tmp_path)
    active = [case for case in cases if case["active"] > 0]
    assert len(active) >= 3 and any(case["vertex"] > 0 for case in active)
    for case in active:
        assert case["kerr"] < 1e-6


def test_a_node_inside_a_reflex_corner_is_pushed_towards_the_corner(tmp_path):
    # A wedge's tip moved into an L-shaped body past its reflex corner V = (1, 1), where
    # it projects onto neither of the corner's segments: the pair pushes it towards V by
    # kPen l_s (|T - V| + c); a pair over neither segment would carry no force at all.
    head, cases, pairs = _vertex_program(tmp_path)
    k, c, tip, corner = head["kPen"], head["clearance"], int(head["tip"]), int(head["corner"])
    assert len(cases) == 5
    for case in cases:                                   # every pair's reaction balances it
        assert abs(case["sumx"]) < 1e-9 and abs(case["sumy"]) < 1e-9

    def vertex_pair(i):
        case = cases[i]
        t = np.array([case["tipx"], case["tipy"]])
        depth = np.hypot(*(t - 1.0))
        (vp,) = [p for p in pairs[i] if p["vertex"] == 1]
        assert int(vp["node"]) == tip and corner in (int(vp["a"]), int(vp["b"]))
        assert vp["gap"] == pytest.approx(-(depth + c), rel=1e-9)
        assert (vp["nx"], vp["ny"]) == pytest.approx(tuple((1.0 - t) / depth), rel=1e-9)
        force = k * case["share"] * (depth + c)
        assert (vp["fx"], vp["fy"]) == pytest.approx(tuple(force * (1.0 - t) / depth), rel=1e-9)
        return case

    # 3 um inside along the diagonal, and off it: vertex pairs
    assert vertex_pair(0)["vertex"] == 1 and vertex_pair(4)["vertex"] == 1
    assert cases[4]["active"] == 1                       # nothing else within the clearance
    assert (cases[4]["ftipx"], cases[4]["ftipy"]) == pytest.approx(
        (pairs[4][0]["fx"], pairs[4][0]["fy"]), rel=1e-12)
    # 1.5 um outside, over both segments: no force
    assert cases[1]["active"] == 0 and cases[1]["ftipx"] == cases[1]["ftipy"] == 0
    # 3 um below the lower arm's top: an ordinary pair along that segment's normal (0, 1)
    (op,) = pairs[2]
    assert op["vertex"] == 0 and int(op["node"]) == tip
    assert (op["nx"], op["ny"]) == (0.0, 1.0)
    assert op["gap"] == pytest.approx(-(0.003 + c), rel=1e-9)
    assert cases[2]["ftipy"] == pytest.approx(k * cases[2]["share"] * (0.003 + c), rel=1e-9)
    # 12 um deep, past the search distance: ignored
    assert cases[3]["active"] == 0


def test_meshes_savemesh_refuses_or_truncates_are_written_in_msh22_and_read_back_exactly(
        tmp_path):
    # Two bodies whose free surfaces overlap: savemesh (bamg) refuses the mesh, as it
    # refused paper-x's last state. A patch of a paper-x state (tests/data), a bond piece
    # overlapping the rest of its bond across an eroded sliver's void: savemesh writes it
    # without 19 of its 54 triangles (the whole state's savemesh file lost 8 so, and
    # readmesh of that file crashed). A mesh of
    # triangles below gmshload's area floor. WriteGmshMesh and ReadMeshAnyFormat give back
    # the same vertices, triangles, regions and edges.
    from cemgran.probing import mesh_file_format, read_freefem_mesh

    prog = _program(tmp_path, "verify_mesh_file.edp")
    shutil.copy(DATA / "overlapping_bond_patch.msh", tmp_path)
    run(prog, args=["-out", "mesh_file.txt", "-patch", "overlapping_bond_patch.msh"],
        timeout=60)
    got = _key_values((tmp_path / "mesh_file.txt").read_text().split())
    # what savemesh makes of them: the valid mesh whole, the overlap refused, the patch cut
    assert got["ok_savemesh_nt"] == 144 and got["lap_savemesh_nt"] == -1
    assert got["patch_savemesh_nt"] < got["patch_nt0"] == 54
    for tag, nt, nbe in (("ok", 144, 42), ("lap", 144, 48), ("patch", 54, 33), ("tiny", 8, 8)):
        assert got[f"{tag}_xy_err"] == 0.0          # 17 digits: the coordinates exactly
        assert got[f"{tag}_tri_diff"] == 0 and got[f"{tag}_edge_diff"] == 0
        assert got[f"{tag}_p1_err"] == 0
        assert got[f"{tag}_nt"] == got[f"{tag}_nt0"] == nt
        assert got[f"{tag}_nbe"] == got[f"{tag}_nbe0"] == nbe
    assert got["lap_area"] == pytest.approx(2.3, rel=1e-12)   # 1 + 1.3 (the overlap counts twice)
    # an older run's savemesh file is still read, to the same triangles
    assert got["ok_sm_tri_diff"] == 0 and got["ok_sm_nt"] == 144
    # Python reads both formats alike
    assert mesh_file_format(tmp_path / "lap.msh") == "gmsh"
    assert mesh_file_format(tmp_path / "ok_savemesh.msh") == "freefem"
    # triangles of 1.25e-11 (gmshload's floor is 1e-8): scaled by 2^20 in the file, exact
    xy, tri, _ = read_freefem_mesh(tmp_path / "tiny.msh")
    assert tri.shape == (8, 3) and xy.max() == 1e-5 and sorted(set(xy[:, 0])) == [0, 5e-6, 1e-5]
    assert got["tiny_area"] == pytest.approx(1e-10, rel=1e-12)
    # (side by side the bodies share the 7 vertices of x = 1; overlapping, none)
    for name, nv in (("ok", 91), ("ok_savemesh", 91), ("lap", 98)):
        xy, tri, reg = read_freefem_mesh(tmp_path / f"{name}.msh")
        assert xy.shape == (nv, 2) and tri.shape == (144, 3)
        np.testing.assert_array_equal(np.unique(reg), [1, 2])
        assert tri.min() == 0 and tri.max() == nv - 1


def test_the_l2_transfer_keeps_a_rough_fields_moments_where_interpolation_does_not(tmp_path):
    # A random P1dc field carried to a finer and to a coarser unrelated mesh. Both
    # transfers keep a linear field; the projection keeps the integral and the first
    # moment (what equilibrium sees of a stress) to the quadrature's accuracy, 6-30 times
    # better than pointwise interpolation (measured 1.3e-4 vs 3.9e-3 for the integral).
    prog = _program(tmp_path, "verify_transfer.edp")
    run(prog, args=["-out", "transfer.txt"], timeout=60)
    got = _key_values((tmp_path / "transfer.txt").read_text().split())
    for tag, tol in (("", 1e-3), ("coarse_", 1e-2)):
        assert got[tag + "lin_l2"] < 1e-12 and got[tag + "lin_ip"] < 1e-12
        for q in ("rough_int", "rough_mx"):
            assert got[tag + q + "_l2"] < tol
            assert got[tag + q + "_l2"] < got[tag + q + "_ip"] / 3


def test_the_remesh_size_at_a_kept_free_surface_avoids_slivers(tmp_path):
    # A rectangle whose free surface (10 edges of 0.1, kept by adaptmesh) is re-meshed
    # with an interior size a quarter of those edges. FreeSurfaceSize gives the edges'
    # length at their vertices and nothing elsewhere; without it as a floor the triangles
    # on the kept edges are slivers (measured least quality 0.089), with it they are
    # well shaped (0.69).
    prog = _program(tmp_path, "verify_surface_size.edp")
    run(prog, args=["-out", "surface_size.txt"], timeout=60)
    got = _key_values((tmp_path / "surface_size.txt").read_text().split())
    assert got["size_err"] < 1e-12 and got["size_off"] == 0
    assert got["kept_plain"] == got["kept_floor"] == 10
    assert got["qmin_floor"] > 0.5
    assert got["qmin_plain"] < 0.2


def test_erosion_removes_crushed_cement_and_what_it_leaves_detached_and_nothing_else(tmp_path):
    """edp/verify_erosion.edp on a bead | bond | bead strip (checks listed there)."""
    prog = _program(tmp_path, "verify_erosion.edp")
    run(prog, args=["-out", "erosion.txt"], timeout=60)
    got = _key_values((tmp_path / "erosion.txt").read_text().split())
    # a ring of 56 marked bond triangles: the 71 bond triangles inside it go with them
    # (measured: 127 removed, every bond triangle below y = 0.32), and no bead triangle
    assert got["cut_ok"] == 1
    assert got["cut_removed"] == got["cut_nt_change"] == got["cut_bond_low"] > got["cut_marked"]
    assert got["cut_low_kept"] == 0 and got["cut_bead_area_change"] == 0
    assert got["cut_removed_area"] == pytest.approx(got["cut_bond_area_change"], rel=1e-12)
    assert got["cut_area_error"] < 1e-12
    # triangle by triangle, the same triangles (centroids, regions) and the same state
    assert got["cut_centroid_error"] == 0 and got["cut_field_error"] == 0
    # the exposed interfaces are free surface now; no interface edge left on the boundary
    assert got["before_label5_outer"] == 0 and got["cut_label5_outer"] == 0
    assert got["cut_label5"] > 0
    assert got["cut_label6"] == got["cut_label6_outer"] > 0
    assert got["cut_label6_length_error"] < 1e-12
    # both interfaces below the ring (2 x 0.32 mm at least) plus the ring's top
    assert got["cut_label6_length"] > 0.64 + 0.2
    # the cap, a bead crushed, a bead set free: refused, the mesh kept
    assert got["cap_ok"] == 0 and got["cap_eroded_total"] == 0
    assert got["bead_crushed"] == 1 and got["bead_ok"] == 0 and got["bead_nt_change"] == 0
    assert got["free_marked"] > 0 and got["free_ok"] == 0
    # a bond vertex moved across its neighbours: only its bond triangles are marked
    assert got["crush_marked"] == got["crush_bond_marked"] > 0 and got["crush_bead"] == 0
    assert got["crush_ok"] == 1 and got["crush_removed"] == got["crush_marked"]
    # two bonds between the beads, one marked along bead 2: refused, the mesh kept (that
    # bond would no longer bridge the beads, although the other still holds bead 2)
    assert got["bridge_marked"] > 0
    assert got["bridge_ok"] == 0 and got["bridge_nt_change"] == 0


def test_the_tangent_check_finds_the_tangent_the_derivative_of_the_residual(tmp_path):
    # -tangent-check 1 (mechanics.idp): after each solve, the tangent's product with the
    # correction against central differences of the residual along it, material and body
    # contact apart. A step's first corrections find new pairs and are made with the
    # pairs' penalty part alone (turn=0); the first made with the exact tangent (turn=1,
    # a fresh factorisation) agrees with the differences: over the 8 steps, a median of
    # 3e-6 (up to 1e-2 where a pair opens within the correction) against 2e-3 for the
    # penalty part at the iteration before it.
    prog = _program(tmp_path, "verify_contact.edp")
    out = run(prog, args=["-tangent-check", "1", "-rigid", "0", "-out", "c.txt"], timeout=120)
    checks = [_key_values(ln.replace("=", " ").split()[1:])
              for ln in out.splitlines() if ln.startswith("TANGENT_CHECK")]
    steps = []
    for c in checks:
        if c["iteration"] == 0:
            steps.append([])
        steps[-1].append(c)
    assert len(steps) == 8
    assert all(st[0]["mode"] == 2 and st[0]["turn"] == 0 for st in steps)
    assert max(st[0]["material"] for st in steps) < 1e-8
    exact, held = [], []
    for st in steps:
        k = next(i for i, c in enumerate(st) if c["turn"] == 1)
        exact.append(st[k]["contact"])
        held.append(st[k - 1]["contact"])
    assert np.median(exact) < 1e-4
    assert np.median(held) > 10 * np.median(exact)


def test_contact_step_limit_passes_a_step_plain_newton_does_not(tmp_path):
    # A 5 um gap within the search distance closed by 20 um in one step, the first guess
    # moving only the wall: the pairs are found but not active, so the first correction,
    # made without their stiffness, drives the upper block 15 um into the lower one. Plain
    # Newton never recovers (the residual stays at 0.67); with corrections capped at 0.5 um
    # of penetration (contact.idp, ContactLimitStep) the step converges.
    prog = _program(tmp_path, "verify_contact.edp")
    args = ["-n", "4", "-g0", "0.005", "-delta", "0.02", "-steps", "1", "-rigid", "0"]
    with pytest.raises(FreeFemError, match="exit 3"):
        run(prog, args=args + ["-out", "plain.txt"], timeout=120)
    run(prog, args=args + ["-max-depth", "5e-4", "-out", "limited.txt"], timeout=120)
    par, a = _contact_rows(tmp_path / "limited.txt")
    delta, lower, upper = a[0, 1], -a[0, 2], -a[0, 3]
    pairs, iters, limits = a[0, 4], a[0, 5], a[0, 8]
    assert limits >= 1
    assert pairs > 0 and iters <= 12
    np.testing.assert_allclose([lower, upper], contact_stress(par, delta)[0], rtol=0.03)


def test_contact_prediction_passes_a_step_plain_newton_does_not(tmp_path):
    # The step of the test above. Solved again with the pairs it closes in the tangent
    # (contact.idp, ContactPredictedSolve), the first correction stops the upper block at
    # the clearance instead of 15 um inside the lower one: measured 5 iterations.
    prog = _program(tmp_path, "verify_contact.edp")
    args = ["-n", "4", "-g0", "0.005", "-delta", "0.02", "-steps", "1", "-rigid", "0"]
    run(prog, args=args + ["-predict", "4", "-out", "predicted.txt"], timeout=120)
    par, a = _contact_rows(tmp_path / "predicted.txt")
    delta, lower, upper = a[0, 1], -a[0, 2], -a[0, 3]
    pairs, iters, limits, predicted = a[0, 4], a[0, 5], a[0, 8], a[0, 9]
    assert limits == 0 and predicted >= pairs > 0
    assert iters <= 10
    np.testing.assert_allclose([lower, upper], contact_stress(par, delta)[0], rtol=0.03)


def test_an_increment_converging_when_its_budget_runs_out_gets_more_iterations(tmp_path):
    # The step of the tests above, predicted, converges in 5 iterations (0.66, 0.095,
    # 5.3e-5, 3.0e-7, 1.4e-9, 8.5e-12). With a budget of 3 it is still converging when the
    # budget runs out: mechanics.idp grants 10 more (the residual below 1e-3 and halved
    # over the last 4 iterations), where plain cutting would lose the whole attempt (on
    # paper-x without it, step 36 was cut at residuals of 9e-6 and 1.4e-6, 8 times in all,
    # and the run stopped). With a budget of 1 (residual 0.095) there is no grace.
    prog = _program(tmp_path, "verify_contact.edp")
    args = ["-n", "4", "-g0", "0.005", "-delta", "0.02", "-steps", "1", "-rigid", "0",
            "-predict", "4"]
    with pytest.raises(FreeFemError, match="exit 3"):
        run(prog, args=args + ["-maxit", "3", "-graces", "0", "-out", "cut.txt"], timeout=120)
    with pytest.raises(FreeFemError, match="exit 3"):
        run(prog, args=args + ["-maxit", "1", "-out", "far.txt"], timeout=120)
    run(prog, args=args + ["-maxit", "3", "-out", "grace.txt"], timeout=120)
    par, a = _contact_rows(tmp_path / "grace.txt")
    assert 3 < a[0, 5] <= 13
    np.testing.assert_allclose(-a[0, 2:4], contact_stress(par, a[0, 1])[0], rtol=0.03)


