"""Wall contacts in the wave problem: what touches a wall at a stored state is in contact.

The loading presses a bead or a bond that reaches a wall back with a penalty, which leaves
its free surface slightly past the wall's plane (0.36 µm on a paper state). In the wave
program such a free-surface edge is part of the wall it touches, as the original flats are
(the source at the piston, the clamp and the receivers at the receiving wall), and a probe
that records nothing is an error (``cemgran.probing.check_signal``). The meshes here are
small FreeFEM meshes of a 1 mm × 1 mm cell: each probe takes well under a second.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from test_probing import first_peak_time, freefem_mesh

from cemgran.config import preset
from cemgran.probing import (
    WALL_CONTACT_TOL_MM,
    NoSignalError,
    WaveMaterials,
    WaveResult,
    check_signal,
    run_wave,
    summed_trace,
)

needs_freefem = pytest.mark.skipif(shutil.which("FreeFem++") is None, reason="no FreeFem++")
CELL = (0.0, 1.0, 0.0, 1.0)             # walls: left, right, bottom, top (mm)
PUSH = 5e-4                             # 0.5 µm past the wall, as a penalty contact leaves it
F = 1.5                                 # MHz


def tof(res: WaveResult) -> float:
    """Time of flight of the summed trace, µs."""
    s = summed_trace(res.traces, res.receiver_region)
    return first_peak_time(res.time, s, F) - first_peak_time(res.time, res.source, F)


def edit_savemesh(src: Path, dst: Path, move: dict[int, tuple[float, float]],
                  relabel: dict[frozenset, int] | None = None) -> None:
    """Copy a savemesh file with vertices moved (0-based index → new x, y) and boundary
    edges relabelled (frozenset of their two 0-based vertices → label)."""
    lines = src.read_text().splitlines()
    nv, nt, nbe = (int(v) for v in lines[0].split())
    for i, (x, y) in move.items():
        lab = lines[1 + i].split()[2]
        lines[1 + i] = f"{x:.17g} {y:.17g} {lab}"
    for k in range(1 + nv + nt, 1 + nv + nt + nbe):
        a, b, lab = lines[k].split()[:3]
        key = frozenset((int(a) - 1, int(b) - 1))
        if relabel and key in relabel:
            lines[k] = f"{a} {b} {relabel[key]}"
    dst.write_text("\n".join(lines) + "\n")


def boundary_edges(path: Path) -> list[tuple[int, int, int]]:
    lines = path.read_text().splitlines()
    nv, nt, nbe = (int(v) for v in lines[0].split())
    out = []
    for ln in lines[1 + nv + nt:1 + nv + nt + nbe]:
        a, b, lab = (int(v) for v in ln.split()[:3])
        out.append((a - 1, b - 1, lab))
    return out


def vertices(path: Path) -> np.ndarray:
    lines = path.read_text().splitlines()
    nv = int(lines[0].split()[0])
    return np.array([ln.split()[:2] for ln in lines[1:1 + nv]], dtype=float)


def materials() -> WaveMaterials:
    return WaveMaterials.from_config(preset("block"))


# ----------------------------------------------------------------------------- (a)


@needs_freefem
@pytest.mark.freefem
@pytest.mark.parametrize("remesh_h", [0.0, 0.05])
def test_a_node_past_the_receiving_wall_changes_nothing(tmp_path, remesh_h):
    # A cement block whose bottom vertex at x = 0.5 is pushed 0.5 µm past the receiving
    # wall, its two edges free surface (as the loading's wall contact leaves a bead). The
    # mesh's lowest y is then -0.5 µm; the receivers belong on the wall's plane y = 0 and
    # on the material there, every one of them.
    m = materials()
    base = freefem_mesh(tmp_path, "block", "mesh Th = square(10, 10);\n"
                                       "Th = change(Th, fregion = 100001);")
    xy = vertices(base)
    p = int(np.argmin(np.hypot(xy[:, 0] - 0.5, xy[:, 1])))
    edges = [frozenset((a, b)) for a, b, lab in boundary_edges(base) if lab == 1 and p in (a, b)]
    assert len(edges) == 2
    pushed = tmp_path / "pushed.msh"
    edit_savemesh(base, pushed, {p: (0.5, -PUSH)}, {e: 6 for e in edges})
    kw = dict(materials=m, frequency_MHz=F, direction="y", n_receivers=50, walls=CELL,
              duration_us=1.0 / m.cp_bond + 1 / F, remesh_h=remesh_h)
    ref = run_wave(tmp_path / "ref", base, **kw)
    res = run_wave(tmp_path / "pushed", pushed, **kw)
    s = res.summary
    assert s["contact_edges_bottom"] == 2
    assert s["material_gap_bottom_mm"] == pytest.approx(-PUSH, rel=1e-9)
    assert s["thickness_mm"] == 1.0 and s["wall_y0"] == 0.0
    assert s["n_receivers_on_material"] == 50
    assert np.all(res.receiver_region == 100001)
    # the receivers over the pushed edges sit on them, past the plane; all of them lie
    # within the push of the plane (bamg's re-meshed boundary follows the state's to
    # 3e-5 mm here: it rounds the kink at the pushed node)
    assert res.receiver_offset.min() < -0.5 * PUSH
    assert np.all(np.abs(res.receiver_offset) <= PUSH)
    assert np.all(np.abs(res.receiver_xy[:, 1]) <= PUSH)
    # every receiver records the direct wave, doubled on the rigid wall
    assert np.all(res.traces.max(axis=1) > 1.5)
    # The node moved by PUSH lengthens no path by more than PUSH: the arrival moves by at
    # most PUSH / c_bond = 2.4e-4 µs (0.05 % of the 0.48 µs transit).
    assert abs(tof(res) - tof(ref)) <= PUSH / m.cp_bond
    assert 1.0 / tof(ref) == pytest.approx(m.cp_bond, rel=0.005)


# ----------------------------------------------------------------------------- (b)

# A cement block [0, 0.6] x [0, 1] (flats on the bottom, top and left walls) and a glass
# bead of radius 0.2 centred at (0.75, 0.2) bonded to its side: the bead's lowest point
# touches the bottom wall's plane; the right wall (x = 1) touches nothing. `flip` turns
# the cell by 180 degrees, so that the bead touches the top wall (the piston) instead.
BLOCK_AND_BEAD = """
real r = 0.2, xc = 0.75, yc = 0.2, xr = 0.6;
real ya = yc - sqrt(r^2 - (xr - xc)^2), yb = yc + sqrt(r^2 - (xr - xc)^2);
real ta = atan2(ya - yc, xr - xc) + 2 * pi, tb = atan2(yb - yc, xr - xc);
border b1(t=0, xr) { x=t; y=0; label=1; }
border b2(t=0, ya) { x=xr; y=t; label=6; }
border a1(t=ta, 1.5*pi) { x=xc + r*cos(t); y=yc + r*sin(t); label=6; }
border a2(t=-0.5*pi, tb) { x=xc + r*cos(t); y=yc + r*sin(t); label=6; }
border b3(t=yb, 1) { x=xr; y=t; label=6; }
border b4(t=xr, 0) { x=t; y=1; label=3; }
border b5(t=1, 0) { x=0; y=t; label=4; }
border ai(t=tb, ta) { x=xc + r*cos(t); y=yc + r*sin(t); label=5; }
mesh Th = buildmesh(b1(30) + b2(4) + a1(20) + a2(40) + b3(34) + b4(30) + b5(50) + ai(10));
Th = change(Th, fregion = ((x-xc)^2 + (y-yc)^2 < r^2) ? 1 : 100001);
if (FLIP) {
    Th = movemesh(Th, [1 - x, 1 - y]);
    int[int] swap = [1, 3, 3, 1, 2, 4, 4, 2];
    Th = change(Th, label = swap);
}
"""


def block_and_bead(tmp: Path, wall: str, **kw) -> dict[str, WaveResult]:
    """Probe (``run_wave`` with ``kw``, along y) the sample with the bead pressed PUSH past
    ``wall`` ("bottom" or "top": ``touching``), and the same sample with the bead 5 µm
    (``apart``) and 2.5 µm (``nearer``) off it: its vertices nearer the wall than that
    moved away from it."""
    flip = wall == "top"
    base = freefem_mesh(tmp, f"bead_{wall}", BLOCK_AND_BEAD.replace("FLIP", str(int(flip))))
    xy = vertices(base)
    d = 1 - xy[:, 1] if flip else xy[:, 1]          # distance to the wall's plane
    bead = np.hypot(xy[:, 0] - (0.25 if flip else 0.75), d - 0.2) > 0.19   # bead rim
    rim = np.flatnonzero(bead & (np.abs(xy[:, 0] - (0.25 if flip else 0.75)) < 0.1))
    low = rim[np.argmin(d[rim])]

    def at(i, dist):
        return (xy[i, 0], (1 - dist) if flip else dist)

    out = {"touching": tmp / f"touch_{wall}.msh"}
    edit_savemesh(base, out["touching"], {low: at(low, -PUSH)})
    for name, gap in (("apart", 0.005), ("nearer", 0.0025)):
        out[name] = tmp / f"{name}_{wall}.msh"
        near = [i for i in rim if d[i] < gap]
        assert len(near) >= 1
        edit_savemesh(base, out[name], {i: at(i, gap) for i in near})
    m = materials()
    kw = dict(materials=m, frequency_MHz=F, direction="y", walls=CELL,
              duration_us=2.0 / m.cp_bond + 1 / F, **kw)
    return {k: run_wave(tmp / k, path, **kw) for k, path in out.items()}


def trace_change(a: WaveResult, b: WaveResult) -> float:
    """Largest difference of the summed traces of two probes, over the second's peak."""
    sa = summed_trace(a.traces, a.receiver_region)
    sb = summed_trace(b.traces, b.receiver_region)
    return float(np.abs(sa - sb).max() / np.abs(sb).max())


@needs_freefem
@pytest.mark.freefem
def test_a_bead_touching_the_receiving_wall_is_clamped_and_recorded(tmp_path):
    r = block_and_bead(tmp_path, "bottom", n_receivers=200)
    touch, apart, nearer = r["touching"], r["apart"], r["nearer"]
    assert touch.summary["contact_edges_bottom"] == 2
    assert apart.summary["contact_edges_bottom"] == 0
    on_bead = touch.receiver_region == 1
    assert on_bead.sum() >= 2 and not np.any(apart.receiver_region == 1)
    # the receivers on the bead sit on its two contact edges: past the plane near the
    # pressed vertex, a fraction of a µm inside it towards the edges' far ends
    off = touch.receiver_offset[on_bead]
    assert off.min() < -0.5 * PUSH and off.max() < 1e-3
    # they record the wave the bead carries down, concentrated on its 20-µm contact
    # (the force through a 0.4-mm bead): a signal well above the source's, not zeros
    t = touch.time
    src = np.trapezoid(touch.source ** 2, t)
    assert np.trapezoid(touch.traces[on_bead].mean(0) ** 2, t) > src
    # the block's own receivers (on its flat, x < 0.6) are the same
    flat = touch.receiver_xy[:, 0] < 0.6
    assert np.array_equal(touch.receiver_region[flat], apart.receiver_region[flat])
    # the clamped bead changes what the wall records far more than moving the bead's
    # rim by 2.5 µm does when it touches nothing
    assert trace_change(touch, apart) > 10 * trace_change(nearer, apart)


@needs_freefem
@pytest.mark.freefem
def test_a_bead_touching_the_piston_carries_the_source(tmp_path):
    r = block_and_bead(tmp_path, "top", n_receivers=100, remesh_h=0.05)
    touch, apart, nearer = r["touching"], r["apart"], r["nearer"]
    st, sa = touch.summary, apart.summary
    assert st["contact_edges_top"] == 2 and sa["contact_edges_top"] == 0
    # the piston pushes on the block's flat (0.6 mm) and, touching, on the bead's contact
    assert sa["source_length_mm"] == pytest.approx(0.6, rel=1e-9)
    assert st["source_length_mm"] == pytest.approx(0.6 + st["contact_length_top_mm"],
                                                   rel=1e-9)
    # the receivers (the block's bottom flat, x in [0.4, 1]) are the same; what they
    # record changes with the bead's share of the source far more than with a 2.5 µm
    # move of the bead's rim when it touches nothing
    assert np.array_equal(touch.receiver_region, apart.receiver_region)
    assert trace_change(touch, apart) > 10 * trace_change(nearer, apart)


# ----------------------------------------------------------------------------- (c)


def _result(traces: np.ndarray, region: np.ndarray, **summary) -> WaveResult:
    t = np.arange(traces.shape[1]) * 0.01
    src = np.where(t <= 1 / F, np.sin(2 * np.pi * F * t), 0.0)
    base = {"wall_tol_mm": WALL_CONTACT_TOL_MM, "wall_y0": 0.0, "wall_y1": 1.0,
            "material_gap_bottom_mm": 0.002, "source_length_mm": 1.0, "thickness_mm": 1.0}
    return WaveResult(time=t, source=src, traces=traces, receiver_position=np.zeros(len(region)),
                      receiver_xy=np.zeros((len(region), 2)), receiver_region=region,
                      summary={**base, **summary}, energy=None)


def test_no_signal_is_an_error_naming_the_probe_and_the_reason():
    n, nt = 4, 300
    ok = _result(np.tile(np.sin(np.arange(nt) * 0.1), (n, 1)), np.full(n, 100001))
    assert check_signal(ok, state="e0.0054", frequency_MHz=F, direction="y") > 0.1
    # no receiver on material: nothing touches the receiving wall
    off = _result(np.zeros((n, nt)), np.zeros(n, dtype=int))
    with pytest.raises(NoSignalError, match=r"e0\.0054 at 1\.5 MHz along y.*none of the 4 "
                                            r"receivers.*bottom wall.*0\.002 mm away"):
        check_signal(off, state="e0.0054", frequency_MHz=F, direction="y")
    # receivers on material that record zeros, or a trace 1e-4 of the source (1e-8 of
    # its energy): no signal
    for scale in (0.0, 1e-4):
        weak = _result(scale * ok.traces, ok.receiver_region)
        weak_text = r"e0\.0054.*record (nothing|4\.49e-08 of the source energy)"
        with pytest.raises(NoSignalError, match=weak_text):
            check_signal(weak, state="e0.0054", frequency_MHz=F, direction="y")
    # nothing under the piston
    nosrc = _result(ok.traces, ok.receiver_region, source_length_mm=0.0)
    with pytest.raises(NoSignalError, match="top wall"):
        check_signal(nosrc, state="e0.0054", frequency_MHz=F, direction="y")
