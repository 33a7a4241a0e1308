"""diffmuscle.plots drawn to PNG and compared with committed baselines
(`matplotlib.testing.compare.compare_images`), one per figure kind, from
fixed data built here (closed forms and tiny simulations); and the text of
every figure: unit symbols, no ASCII stand-ins, no literal subscript braces
outside mathtext. The vector formats are checked to be written atomically
and byte-reproducibly.

Regenerate the baselines (after a deliberate change of a figure, on this
matplotlib and FreeType) with::

    python tests/test_plots_images.py
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import jax.numpy as jnp
import matplotlib as mpl
import matplotlib.testing
import numpy as np
import pytest
from helpers import make_params
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.testing.compare import compare_images

from diffmuscle import plots
from diffmuscle.control import ClosedLoopTrial
from diffmuscle.experiment import Experiment, Trial, load_from_spec
from diffmuscle.outputs import add_format_argument, figure_formats
from diffmuscle.params import Dynamic, FAngle, TwoLine

BASELINE = Path(__file__).parent / "baseline_images" / "test_plots_images"
DPI = 60  # small files; every line and label is still distinct at this size
TOL = 3.0  # rms over pixels (0-255): antialiasing differences pass, a moved line or changed label does not
T = 0.1


@pytest.fixture(autouse=True, scope="module")
def _testing_rc():
    """matplotlib's own test settings (Agg, rcdefaults, its font settings,
    svg.hashsalt), restored afterwards so other modules see the usual rc."""
    with mpl.rc_context():
        matplotlib.testing.setup()
        yield


# --------------------------------------------------------------------------- the fixed data, one builder per figure kind


def _trial():
    n = 30
    t = T * np.arange(n)
    pw = np.where((np.arange(n) >= 3) & (np.arange(n) < 20), 150.0, 0.0)
    spec = {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 85.0}
    rec = Trial("load_b", "load", "b.csv", t, 90.0 + np.sin(t), 0.1 * np.cos(t), pulse_width_us=pw, load=load_from_spec(spec))
    sim = rec.replace(angle_deg=rec.angle_deg + 0.5 * np.sin(2 * t), torque_Nm=rec.torque_Nm - 0.02)
    return plots.plot_trial(rec, sim)


def _iso(params, angle_deg, u_level, name, n=40):
    t = T * np.arange(n)
    u = np.where(np.arange(n) >= 5, u_level, 0.0)
    fa = np.interp(angle_deg, np.asarray(params.f_angle.angle_deg), np.asarray(params.f_angle.torque_Nm))
    steady = u * fa + float(params.passive.M_p0_Nm) - angle_deg / float(params.passive.C_p_deg_per_Nm)
    wobble = 0.004 * np.sin(0.7 * np.arange(n))
    return Trial(name, "isometric", f"{name}.csv", t, np.full(n, angle_deg), steady + wobble, u=u)


def _fit():
    params = make_params("dynamic")
    exp = Experiment(T, (_iso(params, 95.0, 0.5, "iso_095"), _iso(params, 112.0, 0.8, "iso_112")))
    return plots.plot_fit(exp, params)


def _velocity_torque():
    tl = TwoLine(0.7, 0.002, 0.03)
    dyn = Dynamic(0.6, -0.001, 1.0, 8.0, 0.04)
    v = np.linspace(-20.0, 60.0, 25)
    fv = np.where(v > 8.0, 0.6 + 0.001 * v, 1.0 - 0.2 * np.exp(-np.abs(v) / 10.0)) + 0.03 * np.sin(np.arange(25))
    return plots.plot_velocity_torque(v, fv, two_line=tl, dynamic=dyn)


def _angle_torque():
    params = make_params("dynamic")
    other = FAngle([85.0, 100.0, 125.0], [0.1, 0.3, 0.2])
    pts = (np.array([90.0, 100.0, 110.0]), np.array([0.22, 0.26, 0.24]))
    return plots.plot_angle_torque([params, other], ["truth", "fit"], points=pts)


def _burst_responses():
    loads = [
        {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 85.0},
        {"C_deg_per_Nm": 100.0, "zeta": 2.0, "f_n_hz": 1.0, "phi_nom_deg": 90.0},
    ]
    return plots.plot_burst_responses(make_params("dynamic"), loads, rest_before_s=0.5, duration_s=3.0, rest_after_s=1.0, n_sub=4)


def _controller_trial():
    n = 60
    k = np.arange(n)
    r = 90.0 + np.clip(k - 10, 0, 20) - np.clip(k - 40, 0, 20)  # ramp up, hold, ramp down
    phi = r - 1.5 * np.sin(0.2 * k) * (k > 10)
    u = np.clip((r - 90.0) / 25.0 + 0.1, 0.0, 1.0)
    trial = ClosedLoopTrial(
        jnp.asarray(phi),
        jnp.asarray(0.2 * u),
        jnp.asarray(u),
        jnp.asarray(50.0 + 150.0 * u),
        jnp.asarray(u),
        jnp.asarray(r),
        jnp.asarray(1.234),
        jnp.asarray(0),
        jnp.asarray(0),
    )
    return plots.plot_controller_trial(trial, T, title="Fig. 12: B, compensator")


def _study_columns():
    """Two controllers over 4 draws (shared by 12 loads each) and one error drawn per trial."""
    n_draws, n_loads = 4, 12
    draw = np.tile(np.repeat(np.arange(n_draws), n_loads), 2)
    ctrl = np.repeat(np.array(["A", "B"]), n_draws * n_loads)
    err_h1 = np.array([-0.08, 0.02, 0.07, 0.1])[draw]  # per draw: few distinct values
    err_a = np.tile(np.linspace(-0.2, 0.2, n_draws * n_loads), 2)[np.argsort(np.sin(np.arange(2 * n_draws * n_loads)))]
    C = np.tile(np.tile([100.0, 200.0, 400.0], n_loads // 3 * n_draws), 2)
    f_n = np.tile(np.repeat([1.0, 2.0], n_loads // 2 * n_draws), 2)[np.argsort(np.cos(np.arange(2 * n_draws * n_loads)))]
    wave = 0.2 * np.sin(np.arange(ctrl.size))  # a fixed spread
    rms = 1.0 + 4 * np.abs(err_a) + 5 * np.abs(err_h1) + (ctrl == "B") + 0.001 * C + wave
    return {"controller": ctrl, "err_a": err_a, "err_h1": err_h1, "C_deg_per_Nm": C, "f_n_hz": f_n, "rms_deg": rms}


def _rms_against_errors():
    c = _study_columns()
    return plots.rms_against_errors({"err_a": c["err_a"], "err_h1": c["err_h1"]}, c["rms_deg"], c["controller"])


def _rms_heatmap_loads():
    c = _study_columns()
    return plots.rms_heatmap_loads(c["C_deg_per_Nm"], c["f_n_hz"], c["rms_deg"], c["controller"], "C_deg_per_Nm", "f_n_hz")


FIGURES = {
    "trial": _trial,
    "fit": _fit,
    "velocity_torque": _velocity_torque,
    "angle_torque": _angle_torque,
    "burst_responses": _burst_responses,
    "controller_trial": _controller_trial,
    "rms_against_errors": _rms_against_errors,
    "rms_heatmap_loads": _rms_heatmap_loads,
}


@pytest.fixture(scope="module")
def built():
    """Each figure built once for the module's checks (none of them changes it)."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = FIGURES[name]()
        return cache[name]

    yield get
    for fig in cache.values():
        plots.close(fig)


def _draw(fig):
    """Draw `fig` with Agg (every text laid out, every mathtext parsed); **Returns:** the renderer."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


# --------------------------------------------------------------------------- the images


@pytest.mark.parametrize("name", list(FIGURES))
def test_figure_matches_baseline(name, built, tmp_path):
    (path,) = plots.save_figure(built(name), tmp_path, name, ("png",), dpi=DPI)
    expected = BASELINE / f"{name}.png"
    assert expected.is_file(), f"no baseline {expected}; run python tests/test_plots_images.py"
    diff = compare_images(str(expected), str(path), tol=TOL)
    assert diff is None, diff


def test_comparison_sees_a_changed_label(tmp_path):
    """The tolerance is tight enough that one changed axis label fails."""
    fig = _angle_torque()
    fig.axes[0].set_xlabel("joint angle (rad)")
    (path,) = plots.save_figure(fig, tmp_path, "angle_torque", ("png",), dpi=DPI)
    plots.close(fig)
    assert compare_images(str(BASELINE / "angle_torque.png"), str(path), tol=TOL) is not None


# --------------------------------------------------------------------------- the text


def _texts(fig) -> list[str]:
    """Every string a reader sees: titles, axis labels, legends, annotations
    (tick labels are numbers drawn by matplotlib's own formatters)."""
    out = [fig.get_suptitle()] if fig._suptitle is not None else []
    for leg in fig.legends:
        out += [t.get_text() for t in leg.get_texts()] + [leg.get_title().get_text()]
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        out += [ax.get_xlabel(), ax.get_ylabel(), ax.get_title()]
        out += [t.get_text() for t in ax.texts]
        if ax.get_legend() is not None:
            out += [t.get_text() for t in ax.get_legend().get_texts()]
    return [s for s in out if s]


def _outside_math(text: str) -> str:
    parts = re.split(r"(?<!\\)\$", text)
    assert len(parts) % 2 == 1, f"unbalanced $ in {text!r}"
    return "".join(parts[0::2])


# The unit symbols each figure must show, and the ASCII stand-ins none may.
WANTED = {
    "trial": ["µs", "N·m", "$\\varphi$"],
    "fit": ["N·m"],
    "velocity_torque": ["deg/s", "$v_\\mathrm{thr}$", "$f_v$", "$\\tau$"],
    "angle_torque": ["N·m", "$\\varphi$"],
    "burst_responses": ["µs", "N·m", "deg/(N·m)", "$\\zeta$", "$n_\\mathrm{sub}$"],
    "controller_trial": ["µs", "N·m", "$r_{k-2}$", "$r_k$", "$\\varphi_k$"],
    "rms_against_errors": ["(%)", "$h_1$", "mean ± 1 sd"],
    "rms_heatmap_loads": ["deg/(N·m)", "$f_n$"],
}
ASCII = ["N*m", "(us)", " us ", "<=", "->", "s -> inf", "zeta", "phi", "f_velocity", "points (18)"]


@pytest.mark.parametrize("name", list(FIGURES))
def test_text_has_unit_symbols_and_no_literal_subscripts(name, built):
    fig = built(name)
    texts = _texts(fig)
    joined = "\n".join(texts)
    for want in WANTED[name]:
        assert want in joined, (name, want, texts)
    for text in texts:
        plain = _outside_math(text)
        assert "_{" not in plain and "^{" not in plain, (name, text)
        for bad in ASCII:
            assert bad not in plain, (name, bad, text)
    _draw(fig)  # every mathtext string parses


def _overlapping(artists, renderer) -> list[tuple[str, str]]:
    boxes = [(a.get_text() if hasattr(a, "get_text") else type(a).__name__, a.get_window_extent(renderer)) for a in artists]
    return [(boxes[i][0], boxes[j][0]) for i in range(len(boxes)) for j in range(i) if boxes[i][1].overlaps(boxes[j][1])]


@pytest.mark.parametrize("name", list(FIGURES))
def test_tick_labels_and_axis_labels_do_not_overlap(name, built):
    """No two tick labels of an axis touch, and no axis label, title or
    figure legend touches another."""
    fig = built(name)
    renderer = _draw(fig)
    labels = [fig._suptitle] if fig._suptitle is not None else []
    labels += list(fig.legends)
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        for axis in (ax.xaxis, ax.yaxis):
            ticks = [t for t in axis.get_ticklabels() if t.get_visible() and t.get_text()]
            assert not _overlapping(ticks, renderer), (name, ax.get_xlabel() or ax.get_ylabel())
        labels += [t for t in (ax.xaxis.label, ax.yaxis.label, ax.title) if t.get_visible() and t.get_text()]
    assert not _overlapping(labels, renderer), name


def test_user_names_are_not_mathtext():
    c = _study_columns()
    fig = plots.rms_against_errors({"err_a": c["err_a"]}, c["rms_deg"], np.where(c["controller"] == "A", "$x$", "B"))
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[0] == r"controller \$x\$"  # drawn as the characters $x$
    _draw(fig)
    plots.close(fig)


# --------------------------------------------------------------------------- formats


def test_save_figure_formats_atomic_and_reproducible(tmp_path):
    fig = _angle_torque()
    paths = plots.save_figure(fig, tmp_path / "f", "angle_torque", ("png", "pdf", "svg"), dpi=DPI)
    assert [p.name for p in paths] == ["angle_torque.png", "angle_torque.pdf", "angle_torque.svg"]
    assert sorted(p.name for p in (tmp_path / "f").iterdir()) == sorted(p.name for p in paths)  # no temporaries left
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and paths[1].read_bytes()[:5] == b"%PDF-"
    assert b"<svg" in paths[2].read_bytes()[:2000]
    fresh = _angle_torque()  # the same figure built again: the same bytes (no date, a fixed hash salt)
    again = plots.save_figure(fresh, tmp_path / "g", "angle_torque", ("pdf", "svg"), dpi=DPI)
    plots.close(fresh)
    for a, b in zip(paths[1:], again, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
    with pytest.raises(ValueError, match="jpg"):
        plots.save_figure(fig, tmp_path, "x", ("jpg",))
    plots.close(fig)

    # a failed write leaves the earlier file in place and no temporary
    before = paths[0].read_bytes()

    class Broken:
        def savefig(self, *a, **k):
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        plots.save_figure(Broken(), tmp_path / "f", "angle_torque", ("png",))
    assert paths[0].read_bytes() == before and len(list((tmp_path / "f").iterdir())) == 3


def test_format_option():
    p = argparse.ArgumentParser()
    add_format_argument(p)
    assert figure_formats(p.parse_args([]).formats) == ("png",)
    args = p.parse_args(["--format", "pdf,svg", "--format", "PDF", "--format", "png"])
    assert figure_formats(args.formats) == ("png", "pdf", "svg")
    assert figure_formats("svg") == ("png", "svg")
    with pytest.raises(SystemExit) as e:
        p.parse_args(["--format", "jpg"])
    assert e.value.code == 2
    with pytest.raises(ValueError, match="unknown figure format 'jpg'"):
        figure_formats(["pdf", ("svg", "jpg")])


if __name__ == "__main__":  # regenerate the baselines
    with mpl.rc_context():
        matplotlib.testing.setup()
        BASELINE.mkdir(parents=True, exist_ok=True)
        for name, build in FIGURES.items():
            fig = build()
            print(plots.save_figure(fig, BASELINE, name, ("png",), dpi=DPI)[0], file=sys.stderr)
            plots.close(fig)
