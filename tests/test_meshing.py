"""gmsh meshes: the tag contract, CCW triangles, region areas (read back by FreeFEM too)."""

import json
import shutil

import numpy as np
import pytest

from cemgran.config import preset, with_value
from cemgran.meshing import BOND_TAG0, FREE_TAG, INTERFACE_TAG, WALL_TAGS, mesh_stage, read_msh
from cemgran.packing import pack_stage, read_packing

needs_freefem = pytest.mark.skipif(shutil.which("FreeFem++") is None, reason="no FreeFem++")


def _small():
    # The small preset's 52 bonds cannot be placed on 21 beads without crossings, and its
    # 21 beads jam short of the paper's gap range: gaps in [1, 20] µm.
    cfg = preset("small")
    for k, v in {"packing.n_bonds": 40, "packing.g_min": 0.001, "packing.g_max": 0.02}.items():
        cfg = with_value(cfg, k, v)
    return cfg


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("small")
    cfg = _small()
    pack_stage(cfg, out)
    report = mesh_stage(cfg, out)
    return cfg, out, report


@pytest.fixture(scope="module")
def block_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("block")
    cfg = preset("block")
    report = mesh_stage(cfg, out)
    return cfg, out, report


# ----------------------------------------------------------------------------- block


def test_block_is_one_region_with_four_walls(block_run):
    cfg, out, _report = block_run
    W, H = cfg.cell.width, cfg.cell.height
    assert not (out / "packing.h5").exists()
    for name in ("loading", "wave"):
        m = read_msh(out / "mesh" / f"{name}.msh")
        assert set(m.triangle_tags) == {BOND_TAG0}
        assert np.all(m.signed_areas() > 0)
        assert m.region_areas()[BOND_TAG0] == pytest.approx(W * H, rel=1e-12)
        lengths = m.edge_lengths()
        assert set(lengths) == {1, 2, 3, 4}
        assert lengths[1] == pytest.approx(W) and lengths[3] == pytest.approx(W)
        assert lengths[2] == pytest.approx(H) and lengths[4] == pytest.approx(H)
        # Each wall's edges lie on it.
        for tag, (axis, value) in {1: (1, 0.0), 2: (0, W), 3: (1, H), 4: (0, 0.0)}.items():
            pts = m.nodes[m.edges[m.edge_tags == tag]].reshape(-1, 2)
            assert np.allclose(pts[:, axis], value)
        # Uniform size: the mean edge is close to the requested size.
        h = cfg.mesh.h_fine if name == "loading" else cfg.mesh.h_wave
        assert lengths[1] / np.sum(m.edge_tags == 1) == pytest.approx(h, rel=0.05)
    lab = json.loads((out / "mesh" / "labels.json").read_text())
    assert lab == {"beads": [], "bonds": [BOND_TAG0], "walls": WALL_TAGS,
                   "interface": INTERFACE_TAG, "free": FREE_TAG, "bond_tag0": BOND_TAG0}
    assert json.loads((out / "mesh" / "report.json").read_text())["kind"] == "block"


# ----------------------------------------------------------------------------- disks


def _area_bounds(pk, h_bond, h_other):
    """Chord-area bounds: a chord of length l ≤ h on radius R cuts off ≤ l·h²/(12R)."""
    r = pk.radius
    ra, rb = r[pk.pair[:, 0]], r[pk.pair[:, 1]]
    psi = pk.bond_geometry()["psi"]
    la, lb = 2 * ra * psi[:, 0], 2 * rb * psi[:, 1]
    # Both bead arcs and both menisci (arc angle < π each, radius ρ) bulge out of the
    # polygon of their chords: l/R per arc, at most 2π for the two menisci.
    bond = (la / ra + lb / rb + 2 * np.pi) * h_bond**2 / 12
    bead = 2 * np.pi * r * max(h_bond, h_other) ** 2 / (12 * r)
    return 1.05 * bead, 1.05 * bond


def test_tags_follow_the_contract(small_run):
    _cfg, out, _ = small_run
    pk = read_packing(out / "packing.h5")
    lab = json.loads((out / "mesh" / "labels.json").read_text())
    assert lab["beads"] == [1 + i for i in range(pk.n_beads)]
    assert lab["bonds"] == [BOND_TAG0 + j for j in range(pk.n_bonds)]
    assert lab["walls"] == {"bottom": 1, "right": 2, "top": 3, "left": 4}
    for name in ("loading", "wave"):
        m = read_msh(out / "mesh" / f"{name}.msh")
        assert set(m.triangle_tags) == set(lab["beads"]) | set(lab["bonds"])
        assert set(m.edge_tags) == {1, 2, 3, 4, 5, 6}
        assert np.all(m.signed_areas() > 0), "triangles must be counter-clockwise"
        # No vertex without a triangle (FreeFEM would keep it).
        assert len(np.unique(m.triangles)) == len(m.nodes)
        lengths = m.edge_lengths()
        # Wall labels: exactly the flat cuts, chord 2√(2Rc − c²) per cut bead.
        c = pk.wall_cut
        for k, tag in enumerate((1, 2, 3, 4)):
            rr = pk.radius[pk.cut[:, k]]
            assert lengths[tag] == pytest.approx(np.sum(2 * np.sqrt(2 * rr * c - c * c)),
                                                 rel=1e-9)
        # Interfaces: two arcs per bond, chords slightly shorter than the arcs.
        r = pk.radius
        psi = pk.bond_geometry()["psi"]
        arcs = np.sum(2 * r[pk.pair[:, 0]] * psi[:, 0] + 2 * r[pk.pair[:, 1]] * psi[:, 1])
        assert lengths[5] <= arcs and lengths[5] == pytest.approx(arcs, rel=2e-3)
        # Interface edges: each has a bead triangle on one side and a bond on the other.
        _check_interface_sides(m)


def _check_interface_sides(m):
    edges = {}
    for t, tri in enumerate(m.triangles):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            edges.setdefault(frozenset((tri[a], tri[b])), []).append(m.triangle_tags[t])
    for (a, b), tag in zip(m.edges, m.edge_tags):
        sides = edges[frozenset((a, b))]
        if tag == INTERFACE_TAG:
            assert len(sides) == 2 and sorted(s >= BOND_TAG0 for s in sides) == [False, True]
        else:
            assert len(sides) == 1  # walls and free surface bound the sample


def test_region_areas_match_the_analytic_areas(small_run):
    cfg, out, report = small_run
    pk = read_packing(out / "packing.h5")
    mc = cfg.mesh
    sizes = {"loading": (mc.h_fine, report["h_periphery_mm"]),
             "wave": (report["h_wave_bond_mm"], mc.h_wave)}
    for name, (hb, ho) in sizes.items():
        ra = read_msh(out / "mesh" / f"{name}.msh").region_areas()
        bead = np.array([ra[1 + i] for i in range(pk.n_beads)])
        bond = np.array([ra[BOND_TAG0 + j] for j in range(pk.n_bonds)])
        bead_tol, bond_tol = _area_bounds(pk, hb, ho)
        # Inscribed polygons: beads lose the chord segments, bonds gain those of
        # their interfaces; both within the chord bound.
        assert np.all(bead <= pk.bead_area * (1 + 1e-12))
        assert np.all(pk.bead_area - bead <= bead_tol)
        assert np.all(bond >= pk.area * (1 - 1e-12))
        assert np.all(bond - pk.area <= bond_tol)
        rep = report[name]
        assert rep["bond_area_mesh_mm2"] == pytest.approx(bond.sum(), rel=1e-12)
        assert rep["bond_area_exact_mm2"] == pytest.approx(pk.area.sum(), rel=1e-12)
        assert rep["min_sicn"] > 0.3
        assert rep["triangles"] > 1000


def test_loading_mesh_is_graded_and_wave_mesh_uniform(small_run):
    cfg, out, _ = small_run
    mc = cfg.mesh
    for name, lo, hi in (("loading", mc.h_fine, mc.h_coarse), ("wave", None, mc.h_wave)):
        m = read_msh(out / "mesh" / f"{name}.msh")
        p = m.nodes[m.triangles]
        edge = np.sqrt(((p - p[:, [1, 2, 0]]) ** 2).sum(2)).max(1)
        in_bond = m.triangle_tags >= BOND_TAG0
        if name == "loading":
            # Fine in bonds, much coarser somewhere in the bead cores.
            assert np.median(edge[in_bond]) < 1.6 * lo
            assert np.max(edge[~in_bond]) > 0.6 * hi
        else:
            # Bead triangles of about h_wave (no core/periphery contrast); only the
            # bonds and their immediate surroundings are finer.
            assert np.percentile(edge[~in_bond], 95) < 1.5 * hi
            assert 0.6 * hi < np.median(edge[~in_bond]) < 1.3 * hi
            assert np.median(edge[in_bond]) < 0.6 * hi


def _triangles_across(m, pk, j: int, n_samples: int = 400) -> int:
    """How many triangles of bond ``j`` its axis crosses between the two bead surfaces."""
    a, b = pk.pair[j]
    e = pk.center[b] - pk.center[a]
    e = e / np.hypot(*e)
    p0 = pk.center[a] + pk.radius[a] * e
    p1 = pk.center[b] - pk.radius[b] * e
    s = (np.arange(n_samples) + 0.5) / n_samples
    pts = p0 + s[:, None] * (p1 - p0)
    tri = m.triangles[m.triangle_tags == BOND_TAG0 + j]
    x0, x1, x2 = (m.nodes[tri[:, k]] for k in range(3))
    det = (x1[:, 0] - x0[:, 0]) * (x2[:, 1] - x0[:, 1]) - (x2[:, 0] - x0[:, 0]) * (
        x1[:, 1] - x0[:, 1])
    q = pts[:, None, :] - x0[None]
    l1 = (q[..., 0] * (x2[:, 1] - x0[:, 1]) - q[..., 1] * (x2[:, 0] - x0[:, 0])) / det
    l2 = ((x1[:, 0] - x0[:, 0]) * q[..., 1] - (x1[:, 1] - x0[:, 1]) * q[..., 0]) / det
    inside = (l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1 + 1e-9)
    assert inside.any(axis=1).mean() > 0.99    # the axis lies in the bond's mesh
    return len(np.unique(np.argmax(inside, axis=1)[inside.any(axis=1)]))


def test_every_bond_has_the_elements_across_its_thinnest_section(small_run):
    cfg, out, _ = small_run
    pk = read_packing(out / "packing.h5")
    m = read_msh(out / "mesh" / "loading.msh")
    n = [_triangles_across(m, pk, j) for j in range(pk.n_bonds)]
    assert min(n) >= cfg.mesh.bond_elements_across, n
    w = read_msh(out / "mesh" / "wave.msh")
    assert min(_triangles_across(w, pk, j) for j in range(pk.n_bonds)) >= 1


@pytest.mark.parametrize("across", [1.0, 4.0])
def test_the_configuration_s_mesh_estimate_counts_the_elements_across_the_necks(tmp_path,
                                                                                across):
    """The loading mesh's P2 dofs estimated before any mesh exists are within 25 % of the
    meshed ones, at 1 and at 4 elements across the necks (51.7k and 171k dofs on `small`):
    the necks' refinement is most of the mesh at 4 across, a third of it at 1."""
    from cemgran.config import estimated_sizes

    cfg = with_value(preset("small"), "mesh.bond_elements_across", across)
    pack_stage(cfg, tmp_path)
    rep = mesh_stage(cfg, tmp_path)
    meshed = 2 * rep["loading"]["p2_nodes"]
    assert estimated_sizes(cfg)["loading_dofs"] == pytest.approx(meshed, rel=0.25)


def _two_bead_packing(gap: float):
    from cemgran.packing import Packing

    R, cut = 0.5, 0.01
    c1 = (0.6, R - cut)
    c2 = (0.6, c1[1] + 2 * R + gap)
    H = c2[1] + R - cut
    return Packing(center=np.array([c1, c2]), radius=np.array([R, R]),
                   cut=np.array([[True, False, False, False], [False, False, True, False]]),
                   pair=np.array([[0, 1]]), halfwidth=np.array([0.3 * R]), width=1.2,
                   height=H, wall_cut=cut, g_min=0.001, lam=0.0, seed=0)


@pytest.mark.parametrize("gap", [0.003, 0.1])
def test_bond_area_and_neck_converge_under_refinement(tmp_path, gap):
    """One short (3 µm) and one long (100 µm) bond meshed at h_fine = 40, 20, 10 µm with
    3, 6, 12 elements across (the size halved everywhere; at 12 across a 2-µm bond's
    triangles would fall below the 1e-8 mm² FreeFEM reads): the meshed bond area
    converges to the analytic one at second order (chords of arcs), and the neck has its
    elements across at every size."""
    from cemgran.packing import write_packing

    pk = _two_bead_packing(gap)
    errors = []
    for h, n in ((0.04, 3), (0.02, 6), (0.01, 12)):
        cfg = _small()
        for k, v in {"cell.width": pk.width, "cell.height": pk.height, "mesh.h_fine": h,
                     "mesh.bond_elements_across": n,
                     "mesh.h_coarse": 0.1, "mesh.grading_distance": 0.2,
                     "mesh.h_wave": 0.1}.items():
            cfg = with_value(cfg, k, v)
        d = tmp_path / f"h{h}"
        d.mkdir()
        write_packing(pk, d / "packing.h5", cfg)
        rep = mesh_stage(cfg, d)
        m = read_msh(d / "mesh" / "loading.msh")
        errors.append(abs(rep["loading"]["bond_area_mesh_mm2"] / float(pk.area[0]) - 1))
        assert _triangles_across(m, pk, 0) >= n
        assert rep["loading"]["min_sicn"] > 0.3
    # second order: halving h divides the error by about 4 (at least 2.5 here)
    assert errors[0] / errors[1] > 2.5 and errors[1] / errors[2] > 2.5, errors
    assert errors[2] < 1e-3, errors   # measured 1.8e-4 (short bond), 4.5e-4 (long bond)


def test_mesh_stage_needs_the_packing(tmp_path):
    with pytest.raises(FileNotFoundError, match="cemgran pack"):
        mesh_stage(_small(), tmp_path)


def test_scaled_mesh_files_give_back_the_coordinates_exactly(tmp_path):
    from cemgran.meshing import MESH_FILE_SCALE, write_scaled_msh

    xy = [(0.1, 0.3), (29.999999999999996, 1e-7), (1 / 3, 2 / 3)]
    src = tmp_path / "gmsh.msh"
    src.write_text("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n3\n"
                   + "".join(f"{k + 1} {x!r} {y!r} 0\n" for k, (x, y) in enumerate(xy))
                   + "$EndNodes\n$Elements\n1\n1 2 2 7 7 1 2 3\n$EndElements\n")
    dst = tmp_path / "scaled.msh"
    write_scaled_msh(src, dst)
    text = dst.read_text()
    assert text.startswith("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$CemgranScale\n")
    x1 = float(text.split("$Nodes\n")[1].split("\n")[2].split()[1])
    assert x1 == 29.999999999999996 * MESH_FILE_SCALE
    m = read_msh(dst)
    assert m.nodes.tolist() == [list(p) for p in xy]          # exactly, not approximately
    assert m.triangles.tolist() == [[0, 1, 2]] and m.triangle_tags.tolist() == [7]
    with pytest.raises(ValueError, match="already scaled"):
        write_scaled_msh(dst, tmp_path / "twice.msh")


@needs_freefem
@pytest.mark.freefem
def test_freefem_reads_a_gmsh_triangle_down_to_the_floor_the_meshing_stage_checks(tmp_path):
    """gmshload stops on a triangle below FREEFEM_MIN_TRIANGLE_AREA and reads one above;
    written times MESH_FILE_SCALE, the one below is read, to its area."""
    from cemgran import freefem
    from cemgran.meshing import FREEFEM_MIN_TRIANGLE_AREA, write_scaled_msh

    for factor, scaled, ok in ((0.5, False, False), (2.0, False, True), (0.5, True, True)):
        side = (2 * factor * FREEFEM_MIN_TRIANGLE_AREA) ** 0.5     # right triangle's legs
        msh = tmp_path / f"t{factor}{scaled}.msh"
        msh.write_text("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n3\n"
                       f"1 0 0 0\n2 {side!r} 0 0\n3 0 {side!r} 0\n$EndNodes\n"
                       "$Elements\n1\n1 2 2 1 1 1 2 3\n$EndElements\n")
        if scaled:
            write_scaled_msh(msh, msh)
        prog = tmp_path / f"t{factor}{scaled}.edp"
        prog.write_text(f'load "gmsh"\ninclude "{freefem.EDP_DIR / "mesh_file.idp"}"\n'
                        f'mesh Th = square(1, 1);\nReadMeshAnyFormat(Th, "{msh.name}")\n'
                        'cout.precision(17);\ncout << "AREA " << Th.measure << endl;\n')
        if ok:
            area = float(freefem.run(prog).split("AREA ")[1].split()[0])
            assert area == pytest.approx(side * side / 2, rel=1e-14)
        else:
            with pytest.raises(freefem.FreeFemError):
                freefem.run(prog)


def test_an_interrupt_inside_gmsh_s_size_callback_stops_the_meshing(tmp_path, monkeypatch):
    """A Ctrl-C (or cemgran's SystemExit on SIGTERM) raised inside the size callback
    reaches the caller: ctypes alone would print it and let gmsh mesh on."""
    from cemgran import meshing

    cfg = _small()
    pack_stage(cfg, tmp_path)
    plain = meshing._SizeField.__call__
    calls = []

    def interrupted(self, *args):
        calls.append(1)
        if len(calls) == 200:
            raise KeyboardInterrupt
        return plain(self, *args)

    monkeypatch.setattr(meshing._SizeField, "__call__", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mesh_stage(cfg, tmp_path)
    assert len(calls) == 200                  # no size asked for after the interrupt
    assert not list((tmp_path / "mesh").glob("*.msh"))


def test_read_msh_rejects_other_formats(tmp_path):
    bad = tmp_path / "bad.msh"
    bad.write_text("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n")
    with pytest.raises(ValueError, match="2.2"):
        read_msh(bad)


# ----------------------------------------------------------------------------- FreeFEM


def _freefem_check(mesh_path, work):
    from cemgran.freefem import render, run

    prog, _ = render("check_mesh.edp.j2", work / "check.edp", mesh=str(mesh_path),
                     bond_tag0=BOND_TAG0, areas_file="areas.txt",
                     curve_labels=[1, 2, 3, 4, 5, 6])
    records = []
    run(prog, timeout=120, progress=records.append)
    areas = {}
    for line in (work / "areas.txt").read_text().split("\n"):
        if line.strip():
            tag, a = line.split()
            areas[int(tag)] = float(a)
    lengths = {int(r["label"]): float(r["length"]) for r in records if "label" in r}
    totals = next(r for r in records if "bond_area" in r)
    counts = next(r for r in records if "nt" in r)
    return areas, lengths, totals, counts


@needs_freefem
@pytest.mark.freefem
@pytest.mark.parametrize("name", ["loading", "wave"])
def test_freefem_reads_the_regions_and_labels(small_run, tmp_path, name):
    cfg, out, _ = small_run
    pk = read_packing(out / "packing.h5")
    path = out / "mesh" / f"{name}.msh"
    m = read_msh(path)
    areas, lengths, totals, counts = _freefem_check(path, tmp_path)
    assert int(counts["nt"]) == len(m.triangles) and int(counts["nv"]) == len(m.nodes)
    ours = m.region_areas()
    assert set(areas) == set(ours)
    for tag, a in ours.items():
        assert areas[tag] == pytest.approx(a, rel=1e-9)
    for tag, ln in m.edge_lengths().items():
        assert lengths[tag] == pytest.approx(ln, rel=1e-9)
    # FreeFEM's own integrals against the analytic areas of packing.h5.
    bead_tol, bond_tol = _area_bounds(pk, cfg.mesh.h_wave, cfg.mesh.h_wave)
    assert float(totals["bond_area"]) == pytest.approx(pk.area.sum(), abs=bond_tol.sum())
    assert float(totals["bead_area"]) == pytest.approx(pk.bead_area.sum(), abs=bead_tol.sum())


@needs_freefem
@pytest.mark.freefem
def test_freefem_reads_the_block(block_run, tmp_path):
    cfg, out, _ = block_run
    W, H = cfg.cell.width, cfg.cell.height
    areas, lengths, totals, _ = _freefem_check(out / "mesh" / "loading.msh", tmp_path)
    assert areas == {BOND_TAG0: pytest.approx(W * H, rel=1e-12)}
    assert float(totals["bead_area"]) == 0.0
    assert lengths[1] == pytest.approx(W) and lengths[2] == pytest.approx(H)
    assert lengths[5] == 0.0 and lengths[6] == 0.0


def test_plot_mesh_and_zoom(small_run, tmp_path):
    from cemgran.figures import save_figure
    from cemgran.figures.packing import plot_mesh

    _, out, _ = small_run
    p = save_figure(plot_mesh(out / "mesh" / "loading.msh"), tmp_path / "fig3.png")
    assert p.stat().st_size > 20000 and p.with_suffix(".pdf").is_file()
    fig = plot_mesh(out / "mesh" / "wave.msh", window=(1, 3, 0, 1.5))
    assert fig.axes[0].get_xlim() == (1, 3) and fig.axes[0].get_ylim() == (0, 1.5)


def test_mesh_stage_runs_in_a_worker_thread(tmp_path):
    # gmsh must not install its SIGINT handler (signal only works in the main thread).
    import threading

    result = {}

    def work():
        try:
            result["report"] = mesh_stage(preset("block"), tmp_path)
        except Exception as exc:  # noqa: BLE001 - reported below
            result["error"] = exc

    t = threading.Thread(target=work)
    t.start()
    t.join(60)
    assert "error" not in result, result.get("error")
    assert result["report"]["loading"]["triangles"] > 100


@pytest.mark.slow
def test_paper_meshes(tmp_path):
    cfg = preset("paper")
    pack_stage(cfg, tmp_path)
    rep = mesh_stage(cfg, tmp_path)
    pk = read_packing(tmp_path / "packing.h5")
    for name in ("loading", "wave"):
        r = rep[name]
        assert r["min_sicn"] > 0.2      # measured 0.26-0.35: one triangle next to a neck
        m = read_msh(tmp_path / "mesh" / f"{name}.msh")
        assert np.all(m.signed_areas() > 0)
        assert set(m.triangle_tags) == set(range(1, 383)) | set(range(BOND_TAG0,
                                                                       BOND_TAG0 + 956))
        assert r["bond_area_mesh_mm2"] == pytest.approx(pk.area.sum(), rel=0.02)
        assert r["bead_area_mesh_mm2"] == pytest.approx(pk.bead_area.sum(), rel=0.01)
        n_min = cfg.mesh.bond_elements_across if name == "loading" else 1
        assert min(_triangles_across(m, pk, j) for j in range(pk.n_bonds)) >= n_min
    # the loading mesh stays near or below 1 M P2 dofs
    assert 2 * rep["loading"]["p2_nodes"] < 1.2e6


def test_a_gmsh_session_leaves_the_cli_s_signal_handlers_working():
    # gmsh's initialisation resets SIGTERM to its default action in the C library: a
    # `cemgran run` killed after its mesh stage died at once, with no word in its log and
    # its probe pool's semaphores leaked. In a child: both signals, during a session and
    # after it, must reach Python's handlers.
    import subprocess
    import sys

    code = """
import os, signal
from cemgran.cli import terminate_on_sigterm
from cemgran.meshing import gmsh_session
terminate_on_sigterm()
# Python's own Ctrl-C handler, whatever was inherited (a background job ignores SIGINT)
signal.signal(signal.SIGINT, signal.default_int_handler)

def hit(signum):
    try:
        os.kill(os.getpid(), signum)
        for _ in range(1000):
            pass
    except SystemExit as exc:
        return f"exit {exc.code}"
    except KeyboardInterrupt:
        return "interrupt"
    return "nothing"

with gmsh_session():
    print("during", hit(signal.SIGTERM), hit(signal.SIGINT), flush=True)
print("after", hit(signal.SIGTERM), hit(signal.SIGINT), flush=True)
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:2] == ["during exit 143 interrupt",
                                           "after exit 143 interrupt"]
