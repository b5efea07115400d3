"""The paper's figures: drawn on the axes or figure given, returned, with no backend chosen.

Small synthetic inputs (a loading.h5 and probe.h5 written here, analysis rows as dicts);
no FreeFEM. Layout checks measure the drawn text and arrows with the Agg renderer.
"""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.container import ErrorbarContainer
from matplotlib.figure import Figure
from matplotlib.text import Annotation, Text

from cemgran import dvv
from cemgran.figures import dvv as fdvv
from cemgran.figures import loading as fload
from cemgran.figures import probing as fprobe
from cemgran.figures import report_figures, save_figure

# 0.007 % apart: labels written beside their lines in the zoom would run into each other
FIRST_PLASTIC, FIRST_DAMAGE = 0.00125, 0.00132


@pytest.fixture
def loading_h5(tmp_path):
    """A loading.h5 of a 2 × 1 mm sample: the curve, the onsets, one stored state."""
    e = np.linspace(0, 0.012, 31)
    path = tmp_path / "loading.h5"
    with h5py.File(path, "w") as h:
        c = h.create_group("curve")
        c["strain"] = e
        c["stress"] = 12.6e3 * e / (1 + 80 * e)
        c["d_ave"] = np.clip(e - FIRST_DAMAGE, 0, None) * 0.4
        c["area"] = 2.0 * (1 - e)
        h.attrs.update(M0_GPa=12.6, strain_first_plastic=FIRST_PLASTIC,
                       strain_first_damage=FIRST_DAMAGE)
        xs, ys = np.meshgrid(np.linspace(0, 2, 5), np.linspace(0, 1, 3))
        v = np.column_stack([xs.ravel(), ys.ravel()])
        tri = []
        for j in range(2):
            for i in range(4):
                a = 5 * j + i
                tri += [(a, a + 1, a + 6), (a, a + 6, a + 5)]
        tri = np.array(tri)
        n = len(tri)
        g = h.create_group("states/e0.0120")
        g.attrs["strain"] = 0.012
        g["vertices"], g["triangles"] = v, tri
        rng = np.random.default_rng(0)
        g["stress"] = rng.normal(-40, 10, (n, 3, 4))
        g["damage"] = np.tile(np.linspace(0, 0.5, n)[:, None], (1, 3))
        g["eps_p"] = np.tile(np.linspace(0, 1e-3, n)[:, None], (1, 3))
        g["region"] = np.where(np.arange(n) < 4, 100001, 1)      # bond 0: 4 triangles
        g["bond_damage"] = np.array([0.02])
    return path


def write_probe(path, strain=0.0, n_rec=12, snapshot=False):
    """A probe.h5 along y at 1.5 MHz: a pulse arriving at 1 µs on the receivers on beads."""
    f = 1.5
    t = np.arange(0, 4, 1 / (40 * f))
    pulse = np.where((t >= 1) & (t <= 1 + 1 / f), np.sin(2 * np.pi * f * (t - 1)), 0.0)
    bead = np.array([-1, 0, 0, 0, -1, -1, 1, 1, 1, 1, -1, -1])[:n_rec]
    region = np.where(bead >= 0, 1, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as h:
        h["traces"] = np.outer(region, pulse) * (1 - strain)
        h["time"] = t
        h["source"] = pulse
        h["receiver_position"] = np.linspace(0.25, 5.75, n_rec)
        h["receiver_bead"] = bead
        h["receiver_region"] = region
        h.attrs.update(frequency_MHz=f, direction="y", state=f"e{strain:.4f}", strain=strain,
                       thickness_mm=3.0 * (1 - strain))
        if snapshot:
            s = h.create_group("snapshots")
            s["0"] = np.array([0.1, -0.2])
            s["0"].attrs["t_us"] = 0.4
    if snapshot:     # the wave mesh beside it, FreeFEM savemesh: 4 vertices, 2 triangles
        (path.parent / "wave_mesh.msh").write_text(
            "4 2 0\n0 0 1\n6 0 1\n6 3 1\n0 3 1\n1 2 3 1\n1 3 4 1\n")
    return path


def rendered(fig):
    """The Agg renderer of ``fig`` after a full draw (the layout applied)."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def test_importing_the_figures_and_the_report_chooses_no_backend_and_no_pyplot():
    code = ("import sys, matplotlib\n"
            "import cemgran.figures, cemgran.figures.loading, cemgran.figures.probing\n"
            "import cemgran.figures.dvv, cemgran.figures.report_figures, cemgran.report\n"
            "print('matplotlib.pyplot' in sys.modules, matplotlib.get_backend())\n")
    # a backend no module would pick: forcing Agg at import would show as "agg"
    env = dict(os.environ, MPLBACKEND="svg")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout.split()
    assert out == ["False", "svg"]


def test_fig4_draws_into_given_axes_with_d_ave_and_both_onsets_in_one_legend(loading_h5):
    user = Figure(figsize=(10, 4))
    axes = user.subplots(1, 2)
    fig = fload.fig4_stress_strain(loading_h5, axes=axes)
    assert fig is user
    labels = [t.get_text() for t in axes[1].get_legend().get_texts()]
    assert "d_ave (right axis)" in labels
    assert "first plastic bond: ε_macro = 0.125 %" in labels
    assert "first damaged bond: ε_macro = 0.132 %" in labels
    # the zoom's onset lines sit at the onset strains (%)
    xs = sorted(ln.get_xdata()[0] for ln in axes[1].lines if ln.get_label().startswith("first"))
    assert xs == pytest.approx([100 * FIRST_PLASTIC, 100 * FIRST_DAMAGE])
    with pytest.raises(ValueError, match="axes"):
        fload.fig4_stress_strain(loading_h5, axes=axes[:1])


def test_fig4_onset_labels_do_not_overlap_and_the_legend_holds_both_axes(loading_h5):
    fig = fload.fig4_stress_strain(loading_h5)
    renderer = rendered(fig)
    texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text()]
    plastic = [t for t in texts if "first plastic" in t.get_text()]
    damage = [t for t in texts if "first damaged" in t.get_text()]
    assert len(plastic) == len(damage) == 1
    a = plastic[0].get_window_extent(renderer)
    b = damage[0].get_window_extent(renderer)
    assert a.width > 0 and b.width > 0 and not a.overlaps(b)
    (legend,) = fig.legends                          # one legend for both panels
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels[:3] == ["σ_macro", "linear fit M0 = 12.60 GPa (paper 12.6)",
                          "d_ave (right axis)"]
    # no legend text runs into another one or into a panel
    boxes = [t.get_window_extent(renderer) for t in legend.get_texts()]
    assert not any(p.overlaps(q) for i, p in enumerate(boxes) for q in boxes[i + 1:])
    panels = [ax.get_window_extent(renderer) for ax in fig.axes]
    assert not any(p.overlaps(q) for p in boxes for q in panels)


def velocity_rows():
    """Analysis rows as measure.probe_velocity writes them (V = thickness / tof_us)."""
    rows = []
    for strain, tof, std in ((0.0, 1.10, 0.02), (0.004, 1.11, 0.05), (0.008, 1.16, None)):
        th = 3.0 * (1 - strain)
        rows.append({"name": f"e{strain:.4f}", "strain": strain, "thickness_mm": th,
                     "tof_us": tof, "tof_std_us": std, "V_mps": 1e3 * th / tof})
    return rows


def test_fig12_error_bars_are_the_spread_of_v_over_the_receivers(tmp_path, monkeypatch):
    rows = velocity_rows()
    spread = fdvv.velocity_spread_mps(rows)
    assert spread[0] == pytest.approx(rows[0]["V_mps"] * 0.02 / 1.10)
    assert np.isnan(spread[2])                       # no receivers' spread: no bar
    drawn = []
    monkeypatch.setattr(report_figures, "save_figure",
                        lambda fig, path: drawn.append(fig) or path)
    analysis = {"states": rows, "tof_frequency_MHz": 0.75}
    report_figures.fig12_13(None, tmp_path, analysis, tmp_path)
    ax = drawn[0].axes[0]
    (bars,) = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    segments = bars.lines[2][0].get_segments()
    for r, seg in zip(rows[:2], segments):
        (x0, y0), (x1, y1) = seg
        assert x0 == x1 == pytest.approx(100 * r["strain"])
        assert (y1 - y0) / 2 == pytest.approx(r["V_mps"] * r["tof_std_us"] / r["tof_us"])
        assert (y0 + y1) / 2 == pytest.approx(r["V_mps"])
    assert len(segments) == 3 and segments[2].size == 0     # NaN: no bar
    with pytest.raises(ValueError, match="error_mps"):
        fdvv.fig12_velocity([0, 0.01], [3000, 2900], error_mps=[-1, 2])


def test_fig10_has_a_colour_bar_and_the_receiver_arrow_clear_of_the_title(tmp_path):
    probe = write_probe(tmp_path / "initial-1.5-y" / "probe.h5")
    fig = fprobe.plot_gather(probe)
    renderer = rendered(fig)
    (image,) = [im for ax in fig.axes for im in ax.images if im.colorbar is not None]
    assert image.colorbar.ax.get_ylabel() == "σ_yy (MPa)"
    vmin, vmax = image.get_clim()
    assert vmin == -vmax > -1.01                     # the gather's symmetric scale, MPa
    (wall,) = [ax for ax in fig.axes if any(isinstance(t, Annotation) for t in ax.texts)]
    (arrow,) = [t for t in wall.texts if isinstance(t, Annotation)]
    box = arrow.arrow_patch.get_window_extent(renderer)
    assert not box.overlaps(wall.title.get_window_extent(renderer))
    strip = wall.get_window_extent(renderer)
    assert strip.y0 <= box.y0 and box.y1 <= strip.y1          # inside the wall's strip
    # on the receiver in the middle of the widest bead contact (receivers 6 to 9)
    x = wall.transData.inverted().transform([[(box.x0 + box.x1) / 2, 0]])[0, 0]
    positions = np.linspace(0.25, 5.75, 12)
    assert x == pytest.approx(positions[fprobe.default_receiver(np.array(
        [-1, 0, 0, 0, -1, -1, 1, 1, 1, 1, -1, -1]))], abs=0.05)
    with pytest.raises(ValueError, match="receiver"):
        fprobe.plot_gather(probe, receiver=12)


def stretching_result():
    fs = 40.0
    t = np.arange(0, 40, 1 / fs)
    ref = np.sin(2 * np.pi * 0.5 * t) * np.exp(-t / 20)
    cur = np.sin(2 * np.pi * 0.5 * t * 1.002) * np.exp(-t / 20)
    return dvv.stretching(ref, cur, fs, tmin=2, tmax=38, max_stretch=0.01, n_stretch=51)


def mwcs_result():
    fs = 40.0
    t = np.arange(0, 40, 1 / fs)
    rng = np.random.default_rng(1)
    ref = np.convolve(rng.normal(size=t.size), np.hanning(21), "same")
    cur = np.interp(t * 0.998, t, ref)
    return dvv.mwcs(ref, cur, fs, 4, 1, 0.75, 2.25, tmin=2, tmax=38)


def drawings(loading_h5, tmp_path):
    """(name, draw on a given figure → the figure) for every figure function."""
    p0 = write_probe(tmp_path / "initial-1.5-y" / "probe.h5", snapshot=True)
    p1 = write_probe(tmp_path / "e0.0040-1.5-y" / "probe.h5", 0.004, snapshot=True)
    e = [0.0, 0.004, 0.008]
    dbl = [{"index": i, "strain": s, "dl": -s, "dt": 0.01 * i, "dv": -s - 0.01 * i,
            "error": 1e-3 * i} for i, s in enumerate(e)]
    with h5py.File(loading_h5) as h:
        area = h["curve/area"][()], h["curve/strain"][()]
    return [
        ("fig4", lambda f: fload.fig4_stress_strain(loading_h5, axes=f.subplots(1, 2))),
        ("fig5", lambda f: fload.fig5_stress_maps(loading_h5, axes=f.subplots(2, 1))),
        ("fig6", lambda f: fload.fig6_damage_map(loading_h5, fig=f)),
        ("fig15", lambda f: fload.fig15_damage_anisotropy(
            np.array([0.1]), [(0.012, np.array([0.02]))], area[1], area[0],
            axes=f.subplots(1, 2))),
        ("fig9", lambda f: fprobe.plot_snapshots([[p0, p1]], time_us=0.4, fig=f)),
        ("fig10", lambda f: fprobe.plot_gather(p0, fig=f)),
        ("fig11", lambda f: fprobe.plot_receiver_states([p0, p1], ax=f.add_subplot())),
        ("fig12", lambda f: fdvv.fig12_velocity(e, [2700, 2690, 2550], ax=f.add_subplot())),
        ("fig13", lambda f: fdvv.fig13_d_macro(e, [0, 0.01, 0.03], d_ave=[0, 1e-3, 3e-3],
                                               ax=f.add_subplot())),
        ("fig14", lambda f: fdvv.fig14_doublet(dbl, tof_stats={"strain": e,
                                                               "dv": [0, -0.01, -0.03]},
                                               axes=f.subplots(1, 2))),
        ("fig16", lambda f: fdvv.fig16_anisotropy(e, [0, -0.02, -0.07], [0, -0.01, -0.035],
                                                  ax=f.add_subplot())),
        ("mwcs", lambda f: fdvv.mwcs_diagnostic(mwcs_result(), axes=f.subplots(2, 1))),
        ("stretching", lambda f: fdvv.stretching_diagnostic(stretching_result(),
                                                            ax=f.add_subplot())),
    ]


def test_figure_6_titles_each_zoom_with_its_bonds_damage_and_area(loading_h5):
    fig = fload.fig6_damage_map(loading_h5)
    assert fig.axes[2].get_title() == "1: bond 0, ∫d = 2.00e-02 mm²"
    with h5py.File(loading_h5, "a") as h:
        h["states/e0.0120/bond_area_ratio"] = np.array([0.714])
    fig = fload.fig6_damage_map(loading_h5)
    assert fig.axes[2].get_title() == "1: bond 0, ∫d = 2.00e-02 mm², area 71 %"


def test_every_figure_draws_into_the_figure_given_and_returns_it(loading_h5, tmp_path):
    for name, draw in drawings(loading_h5, tmp_path):
        user = Figure(figsize=(8, 5))
        fig = draw(user)
        assert fig is user, name
        assert any(ax.has_data() for ax in fig.axes), name
        rendered(fig)                                # draws without error


def test_save_figure_writes_png_and_pdf_headless(loading_h5, tmp_path):
    out = save_figure(fload.fig4_stress_strain(loading_h5), tmp_path / "sub" / "fig04.png")
    assert out == tmp_path / "sub" / "fig04.png"
    assert out.stat().st_size > 10_000 and out.with_suffix(".pdf").stat().st_size > 5_000


def test_report_figures_are_written_once_into_the_report(tmp_path, loading_h5):
    from cemgran.config import load_config

    cfg = load_config("small")
    rdir = tmp_path / "report"
    paths = report_figures.fig4_5_6(cfg, tmp_path, {}, rdir)
    assert [p.name for p in paths] == ["fig04_stress_strain.png", "fig05_stress_maps.png",
                                       "fig06_damage.png"]
    assert sorted(p.name for p in tmp_path.rglob("*.png")) == sorted(p.name for p in paths)


def test_figure_8_shows_the_mesh_the_waves_run_on(tmp_path, monkeypatch):
    from cemgran.config import preset, with_value
    from cemgran.figures import packing as fpack

    drawn = []

    def plot_mesh(path, window=None, title=None):
        drawn.append((str(Path(path).relative_to(run)), title))
        return Figure()

    monkeypatch.setattr(fpack, "plot_mesh", plot_mesh)
    run = tmp_path / "run"
    (run / "mesh").mkdir(parents=True)
    for name in ("loading.msh", "wave.msh"):
        (run / "mesh" / name).write_text("")
    cfg = preset("small")                        # probe.mesh_source = "state"
    report_figures.fig3_8(cfg, run, {}, tmp_path)
    assert drawn[1][0] == "mesh/loading.msh" and "own loading meshes" in drawn[1][1]
    own = run / "loading" / "states" / "initial" / "mesh.msh"
    own.parent.mkdir(parents=True)
    own.write_text("")
    (own.parent / "damage.txt").write_text("")     # a stored state: its mesh and damage
    report_figures.fig3_8(cfg, run, {}, tmp_path)
    assert drawn[3][0] == "loading/states/initial/mesh.msh"
    report_figures.fig3_8(with_value(cfg, "probe.mesh_source", "loading"), run, {}, tmp_path)
    assert drawn[4] == ("mesh/loading.msh", "loading mesh")
    assert drawn[5] == ("mesh/wave.msh", "wave mesh")
