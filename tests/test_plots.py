"""diffmuscle.plots: every figure drawn with the Agg backend (conftest), and
the data in its axes checked against the inputs and against independent
computations (closed-form steady states, the factors' own formulas)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_params

from diffmuscle import plots
from diffmuscle.control import ClosedLoopTrial
from diffmuscle.experiment import Experiment, Trial, load_from_spec
from diffmuscle.load import SecondOrderLoad
from diffmuscle.params import FAngle
from diffmuscle.plant import ContinuousPlant
from diffmuscle.simulate import simulate_load

T = 0.1


@pytest.fixture(scope="module")
def params():
    return make_params("dynamic")


def lines(ax):
    return [(np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)) for ln in ax.get_lines()]


def labelled(fig):
    for ax in fig.axes:
        if ax.get_visible() and not ax.get_label() == "<colorbar>":
            assert ax.get_ylabel(), f"unlabelled y axis in {ax.get_title()!r}"
    return True


def iso_trial(params, angle_deg=95.0, u_level=0.5, n=40, name="iso"):
    """An isometric train with its closed-form steady torque as 'data' (plus a
    known offset), independent of the simulator."""
    t = T * np.arange(n)
    u = np.where(np.arange(n) >= 5, u_level, 0.0)
    fa = np.interp(angle_deg, np.asarray(params.f_angle.angle_deg), np.asarray(params.f_angle.torque_Nm))
    mp = float(params.passive.M_p0_Nm) - angle_deg / float(params.passive.C_p_deg_per_Nm)
    steady = u * fa + mp  # A_ss = u, fv = 1 (isometric)
    return Trial(name, "isometric", f"{name}.csv", t, np.full(n, angle_deg), steady + 0.001, u=u), steady


# --------------------------------------------------------------------------- trial and fit


def test_plot_trial_data_and_overlay(params):
    n = 30
    t = T * np.arange(n)
    pw = np.where((np.arange(n) >= 3) & (np.arange(n) < 20), 150.0, 0.0)
    spec = {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 85.0}
    rec = Trial("b", "load", "b.csv", t, 90.0 + np.sin(t), 0.1 * np.cos(t), pulse_width_us=pw, load=load_from_spec(spec))
    sim = rec.replace(angle_deg=rec.angle_deg + 1.0, torque_Nm=rec.torque_Nm - 0.02)
    fig = plots.plot_trial(rec, sim)
    ax_s, ax_m, ax_a = fig.axes
    assert ax_s.get_ylabel() == "pulse width (µs)" and ax_m.get_ylabel() == "torque $M$ (N·m)"
    assert ax_a.get_ylabel() == r"joint angle $\varphi$ (deg)"
    assert ax_a.get_xlabel() == "time (s)"
    ((xs, ys),) = lines(ax_s)
    np.testing.assert_array_equal(xs, t)
    np.testing.assert_array_equal(ys, pw)
    (_, m_rec), (_, m_sim) = lines(ax_m)
    np.testing.assert_array_equal(m_rec, rec.torque_Nm)
    np.testing.assert_allclose(m_sim - m_rec, -0.02, atol=1e-12)
    (_, a_rec), (_, a_sim) = lines(ax_a)
    np.testing.assert_allclose(a_sim - a_rec, 1.0, atol=1e-12)
    plots.close(fig)

    # an imposed trial given as u: no simulated angle (it is the imposed one)
    imp = Trial("s", "imposed", "s.csv", t, 90.0 + t, np.zeros(n), u=np.full(n, 0.3))
    fig = plots.plot_trial(imp, imp)
    assert fig.axes[0].get_ylabel() == "recruitment $u$"
    assert len(lines(fig.axes[2])) == 1 and len(lines(fig.axes[1])) == 2
    with pytest.raises(ValueError, match="samples"):
        plots.plot_trial(imp, imp.replace(t_s=t[:5], angle_deg=imp.angle_deg[:5], torque_Nm=imp.torque_Nm[:5], u=imp.u[:5]))
    plots.close(fig)


def test_plot_fit_model_is_teacher_forced_and_residuals(params):
    tr1, steady1 = iso_trial(params, 95.0, 0.5, name="iso_a")
    tr2, steady2 = iso_trial(params, 112.0, 0.8, name="iso_b")
    tr3, _ = iso_trial(params, 120.0, 0.3, name="iso_c")
    exp = Experiment(T, (tr1, tr2, tr3))
    fig = plots.plot_fit(exp, params, trials=["iso_a", "iso_b"])
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert len(visible) == 4  # torque + residual per trial; row-major: torques on row 0, residuals on row 1
    for tr, steady, (ax_m, ax_r) in [(tr1, steady1, visible[0::2]), (tr2, steady2, visible[1::2])]:
        (t, data), (_, model) = lines(ax_m)
        np.testing.assert_array_equal(data, tr.torque_Nm)
        # the model's isometric torque converges to the closed form u*f_angle + Mp
        np.testing.assert_allclose(model[-1], steady[-1], rtol=0, atol=1e-9)
        # and before any stimulation acts (u_{k-1} = 0, k <= 5) it is the passive torque
        np.testing.assert_allclose(model[:6], steady[0], atol=1e-12)
        (_, res), _zero = lines(ax_r)
        np.testing.assert_allclose(res, model - data, atol=1e-15)
        np.testing.assert_allclose(res[-1], -0.001, atol=1e-9)
        assert "rms" in ax_m.get_title() and ax_r.get_ylabel() == "residual (N·m)"
    assert labelled(fig)
    plots.close(fig)
    fig = plots.plot_fit(exp, params, max_columns=2)  # 3 trials in a 2x2 grid: one cell hidden
    assert sum(ax.get_visible() for ax in fig.axes) == 6
    plots.close(fig)
    with pytest.raises(KeyError, match="no trial named"):
        plots.plot_fit(exp, params, trials=["nope"])


# --------------------------------------------------------------------------- factors


def test_plot_velocity_torque_forms_and_points():
    from diffmuscle.params import Dynamic, TwoLine

    tl = TwoLine(0.7, 0.002, 0.03)
    dyn = Dynamic(0.6, -0.001, 1.0, 8.0, 0.04)
    rng = np.random.default_rng(1)
    v_pts = rng.uniform(-20, 60, 50)
    fv_pts = rng.uniform(0.4, 1.0, 50)
    fig = plots.plot_velocity_torque(v_pts, fv_pts, two_line=tl, dynamic=dyn)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "angular velocity $v$ (deg/s)" and ax.get_ylabel() == "velocity factor $f_v$"
    got = {ln.get_label(): (np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)) for ln in ax.get_lines()}
    np.testing.assert_array_equal(got["estimates, eq. (18)"][0], v_pts)
    np.testing.assert_array_equal(got["estimates, eq. (18)"][1], fv_pts)
    v, fv = got["two-line"]
    assert v.min() <= -20 and v.max() >= 60
    want, _ = tl(jnp.asarray(v), jnp.full(v.shape, jnp.inf), T)  # the factor's own formula
    np.testing.assert_allclose(fv, np.asarray(want), atol=1e-12)
    # the lines meet at (1-h1)/(h3-h2) = 10.71 deg/s: the drawn curve is continuous there
    v_meet = (1 - 0.7) / (0.03 - 0.002)
    np.testing.assert_allclose(np.interp(v_meet, v, fv), 1 - 0.03 * v_meet, atol=2e-3)
    va, fa = got[r"dynamic, $v > v_\mathrm{thr}$"]
    assert np.all(va > 8.0)
    want, E = dyn(jnp.asarray(va), jnp.zeros(va.shape), T)
    np.testing.assert_allclose(fa, np.asarray(want), atol=1e-12)
    assert np.all(np.asarray(E) == 1.0)  # the state E = exp(-s/tau): s reset to 0
    vb, fb = got[r"dynamic, $v \leq v_\mathrm{thr}$, recovered ($s \to \infty$)"]
    assert np.all(vb <= 8.0) and np.all(fb == 1.0)
    want, _ = dyn(jnp.asarray(vb), jnp.zeros(vb.shape), T)  # E = 0 is s = inf
    np.testing.assert_allclose(fb, np.asarray(want), atol=1e-12)
    vc, fc = got[r"dynamic, $v \leq v_\mathrm{thr}$, just after shortening ($s = 0$)"]
    np.testing.assert_allclose(fc, 0.6)
    # just after a fast movement (s = 0, one step later s = T) the factor is h1 + (1-h1)*(1-exp(-T/tau)) ~ h1
    want, _ = dyn(jnp.asarray(vc), jnp.ones(vc.shape), T)  # E = 1 is s = 0
    np.testing.assert_allclose(fc, np.asarray(want), atol=(1 - 0.6) * (1 - np.exp(-T)) + 1e-12)
    # the threshold: a labelled vertical line at thr
    tx, _ = got[r"threshold $v_\mathrm{thr}$ = 8 deg/s"]
    np.testing.assert_array_equal(tx, [8.0, 8.0])
    # the recovery arrow goes from h1 (s = 0) to 1 (s -> inf), below thr
    (arrow,) = [t for t in ax.texts if getattr(t, "arrow_patch", None) is not None]
    assert arrow.xy[1] == 1.0 and arrow.xyann[1] == 0.6 and arrow.xy[0] < 8.0
    assert any(r"$\tau$ = 1 s" in t.get_text() for t in ax.texts)
    plots.close(fig)
    fig = plots.plot_velocity_torque([], [], two_line=tl)  # no points
    assert [ln.get_label() for ln in fig.axes[0].get_lines()] == ["two-line"]
    plots.close(fig)
    with pytest.raises(ValueError, match="velocities"):
        plots.plot_velocity_torque([1.0, 2.0], [1.0])


def test_plot_angle_torque_curves_knots_points(params):
    other = FAngle([85.0, 100.0, 125.0], [0.1, 0.3, 0.2])
    pts = (np.array([90.0, 100.0]), np.array([0.22, 0.26]))
    fig = plots.plot_angle_torque([params, other], ["truth", "fit"], points=pts)
    ax = fig.axes[0]
    assert ax.get_xlabel() == r"joint angle $\varphi$ (deg)" and "(N·m)" in ax.get_ylabel()
    (x0, y0), (k0x, k0y), (x1, y1), (k1x, k1y), (legend_knots, _), (px, py) = lines(ax)
    assert legend_knots.size == 0  # a legend entry for every curve's knot markers
    assert x0.min() == 70.0 and x0.max() == 140.0  # knots 80..130 plus 10 deg each side
    np.testing.assert_allclose(y0, np.asarray(params.f_angle(jnp.asarray(x0))), atol=1e-12)
    np.testing.assert_allclose(y1, np.asarray(other(jnp.asarray(x1))), atol=1e-12)
    assert y1[0] == 0.1 and y1[-1] == 0.2  # constant beyond the end knots
    np.testing.assert_array_equal(k0x, np.asarray(params.f_angle.angle_deg))
    np.testing.assert_array_equal(k1y, [0.1, 0.3, 0.2])
    np.testing.assert_array_equal(px, pts[0])
    np.testing.assert_array_equal(py, pts[1])
    plots.close(fig)
    with pytest.raises(ValueError, match="labels"):
        plots.plot_angle_torque([params], ["a", "b"])


# --------------------------------------------------------------------------- burst responses (Fig. 7)


def static_balance_deg(C, phi_nom, knots_deg, knots_Nm, fv, M_p0, C_p):
    """The angle where the load's spring balances the muscle at A = 1 (a fine grid search)."""
    grid = np.linspace(80, 140, 600001)
    g = (grid - phi_nom) / C - (np.interp(grid, knots_deg, knots_Nm) * fv + M_p0 - grid / C_p)
    return grid[np.argmin(np.abs(g))]


def test_plot_burst_responses_rest_and_plateau(params):
    loads = [
        {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 85.0},
        {"C_deg_per_Nm": 100.0, "zeta": 2.0, "f_n_hz": 1.0, "phi_nom_deg": 90.0},
    ]
    fig = plots.plot_burst_responses(params, loads, rest_before_s=0.5, duration_s=6.0, rest_after_s=0.5, n_sub=4)
    ax_s, ax_a, ax_m = fig.axes
    assert ax_a.get_ylabel() == r"joint angle $\varphi$ (deg)" and ax_m.get_ylabel() == "torque $M$ (N·m)"
    assert ax_m.get_xlabel() == "time (s)" and ax_s.get_ylabel() == "pulse width (µs)"
    ((t, pw),) = lines(ax_s)
    np.testing.assert_array_equal(pw[:5], 0.0)
    np.testing.assert_array_equal(pw[5:65], 200.0)  # the saturation knot
    M_p0, C_p = float(params.passive.M_p0_Nm), float(params.passive.C_p_deg_per_Nm)
    kx, ky = np.asarray(params.f_angle.angle_deg), np.asarray(params.f_angle.torque_Nm)
    h1, tau = float(params.f_velocity.h1), float(params.f_velocity.tau_s)
    for spec, (_, phi), (_, M) in zip(loads, lines(ax_a), lines(ax_m), strict=True):
        C, phi_nom = spec["C_deg_per_Nm"], spec["phi_nom_deg"]
        rest = (phi_nom + C * M_p0) / (1 + C / C_p)  # MODEL.md's rest angle, closed form
        np.testing.assert_allclose(phi[:6], rest, atol=1e-9)
        np.testing.assert_allclose(M[:6], M_p0 - rest / C_p, atol=1e-12)
        # plateau: the load's static balance (phi - phi_nom)/C = f_angle(phi)*fv + M_p0 - phi/C_p
        # with A = 1 and fv between its value 4 s after the last fast movement and 1
        lo = static_balance_deg(C, phi_nom, kx, ky, 1 - (1 - h1) * np.exp(-4.0 / tau), M_p0, C_p)
        hi = static_balance_deg(C, phi_nom, kx, ky, 1.0, M_p0, C_p)
        assert lo - 1e-3 <= phi[64] <= hi + 1e-3, (lo, phi[64], hi)
        # the muscle's torque balances the load's spring, up to its (slow, fv still recovering) damping term
        np.testing.assert_allclose(M[64], (phi[64] - phi_nom) / C, atol=1e-3)
        # and it is what simulate_load gives
        load = SecondOrderLoad.from_natural(C, spec["zeta"], spec["f_n_hz"], phi_nom)
        out = simulate_load(params, load, params.recruitment(jnp.asarray(pw)), ContinuousPlant(4))
        np.testing.assert_allclose(phi, np.asarray(out.angle_deg), atol=1e-12)
    assert fig.legends[0].get_texts()[0].get_text() == r"$C$ = 200 deg/(N·m), $\zeta$ = 1, $f_n$ = 2 Hz"
    plots.close(fig)


# --------------------------------------------------------------------------- controller trial (Figs. 11-14)


def test_plot_controller_trial_delayed_reference():
    n = 25
    r = 90.0 + np.minimum(np.arange(n), 10.0)
    phi = r - 0.5
    u = np.linspace(0, 1, n)
    res = ClosedLoopTrial(
        jnp.asarray(phi),
        jnp.asarray(0.01 * u),
        jnp.asarray(u),
        jnp.asarray(50 + 150 * u),
        jnp.asarray(u),
        jnp.asarray(r),
        jnp.asarray(1.234),
        jnp.asarray(0),
        jnp.asarray(0),
    )
    fig = plots.plot_controller_trial(res, T_sp_s=0.2, title="B")
    ax_u, ax_m, ax_a, ax_pw = fig.axes
    assert ax_u.get_ylabel() == "recruitment $u$" and ax_pw.get_ylabel() == "pulse width (µs)"
    assert ax_a.get_ylabel() == r"joint angle $\varphi$ (deg)"
    assert [t.get_text() for t in ax_u.get_legend().get_texts()] == ["recruitment $u_k$", "pulse width"]
    ((t, uu),) = lines(ax_u)
    np.testing.assert_allclose(t, 0.2 * np.arange(n))
    np.testing.assert_array_equal(uu, u)
    np.testing.assert_array_equal(lines(ax_pw)[0][1], 50 + 150 * u)
    np.testing.assert_allclose(lines(ax_m)[0][1], 0.01 * u)
    got = {ln.get_label(): np.asarray(ln.get_ydata(), float) for ln in ax_a.get_lines()}
    np.testing.assert_array_equal(got["reference $r_k$"], r)
    # r_{k-2}, with r_j = r_0 for j < 0
    np.testing.assert_array_equal(got["delayed reference $r_{k-2}$"], np.r_[r[0], r[0], r[:-2]])
    np.testing.assert_array_equal(got[r"angle $\varphi_k$"], phi)
    assert fig.get_suptitle() == "B: rms error 1.23 deg"
    plots.close(fig)
    np.testing.assert_array_equal(plots.delayed_reference([1.0], 2), [1.0])
    with pytest.raises(ValueError, match="one trial"):
        plots.plot_controller_trial(res._replace(angle_deg=jnp.zeros((2, n))))


# --------------------------------------------------------------------------- study plots


@pytest.fixture(scope="module")
def study_columns():
    rng = np.random.default_rng(3)
    n_per = 60
    ctrl = np.repeat(np.array(["A", "B"]), n_per)
    err_a = np.tile(rng.uniform(-0.2, 0.2, n_per), 2)
    grid = np.tile(np.array([-0.1, 0.0, 0.1]), 2 * n_per // 3)
    C = np.tile(np.repeat([100.0, 200.0, 400.0], n_per // 3), 2)
    f_n = np.tile(np.tile([1.0, 2.0], n_per // 2), 2)
    rms = 1.0 + 3 * np.abs(err_a) + (ctrl == "B") + 0.001 * C + rng.normal(0, 0.05, 2 * n_per)
    rms[7] = np.nan  # a failed trial is left out
    return {
        "controller": ctrl,
        "err_a": err_a,
        "err_f_angle_scale": grid,
        "C_deg_per_Nm": C,
        "zeta": np.ones(2 * n_per),
        "f_n_hz": f_n,
        "phi_nom_deg": np.full(2 * n_per, 85.0),
        "rms_deg": rms,
    }


def quantile_bin_means(x, y, n_bins):
    """Mean of y per quantile bin of x, bin by bin (the independent computation)."""
    edges = np.quantile(x, np.linspace(0, 1, n_bins + 1))
    out = []
    for b in range(n_bins):
        lo, hi = edges[b], edges[b + 1]
        m = (x >= lo) & ((x < hi) if b < n_bins - 1 else (x <= hi))
        out.append((x[m].mean(), y[m].mean(), y[m].std(ddof=1)))
    return np.array(out).T


def test_binned_stats_groups_or_quantiles():
    # a few values shared by many trials: one bin per value, sample sd, NaN left out
    x = np.repeat([0.3, -0.1, 0.2], 5)
    y = np.arange(15.0)
    y[0] = np.nan
    c, m, sd, n = plots.binned_stats(x, y)
    np.testing.assert_array_equal(c, [-0.1, 0.2, 0.3])
    np.testing.assert_array_equal(n, [5, 5, 4])
    np.testing.assert_allclose(m, [7.0, 12.0, 2.5], rtol=1e-15)
    np.testing.assert_allclose(sd, [np.std(y[5:10], ddof=1), np.std(y[10:], ddof=1), np.std(y[1:5], ddof=1)], rtol=1e-14)
    # distinct values: quantile bins of equal counts, n // 30 of them
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 1, 300), rng.normal(size=300)
    c, m, sd, n = plots.binned_stats(x, y)
    assert c.size == 10 and np.all(n == 30)
    np.testing.assert_allclose(np.stack([c, m, sd]), quantile_bin_means(x, y, 10), rtol=1e-12)
    assert np.all(np.diff(c) > 0)
    assert all(a.size == 0 for a in plots.binned_stats([], []))


def test_rms_against_errors_points_and_binned_means(study_columns):
    c = study_columns
    fig = plots.rms_against_errors(
        {"err_a": c["err_a"], "err_f_angle_scale": c["err_f_angle_scale"], "err_recruitment_shift_us": c["err_a"]},
        c["rms_deg"],
        c["controller"],
        units={"err_a": "-", "err_recruitment_shift_us": "us"},
        absolute={"err_recruitment_shift_us": True},
    )
    ax_a, ax_g, ax_us = fig.axes[:3]
    assert ax_a.get_ylabel() == "rms error (deg)" and ax_a.get_xlabel() == "relative error in $a$\nplant/model − 1 (%)"
    assert ax_us.get_xlabel() == "error in recruitment shift\nplant − model (µs)"
    dots_A, mean_A, dots_B, mean_B = lines(ax_a)
    finite_A = (c["controller"] == "A") & np.isfinite(c["rms_deg"])
    # a relative error is drawn in %
    np.testing.assert_allclose(np.sort(dots_A[0]), np.sort(100 * c["err_a"][finite_A]), rtol=1e-15)
    np.testing.assert_array_equal(np.sort(dots_B[1]), np.sort(c["rms_deg"][c["controller"] == "B"]))
    np.testing.assert_allclose(np.sort(lines(ax_us)[0][0]), np.sort(c["err_a"][finite_A]), rtol=1e-15)  # absolute: as is
    # an error drawn per trial: quantile bins (59 trials: 3 bins), the mean line over their centres, a ± 1 sd band
    want = quantile_bin_means(100 * c["err_a"][finite_A], c["rms_deg"][finite_A], 3)
    np.testing.assert_allclose(mean_A[0], want[0], rtol=1e-12)
    np.testing.assert_allclose(mean_A[1], want[1], rtol=1e-12)
    band = ax_a.collections[0].get_paths()[0].vertices
    np.testing.assert_allclose(band[:, 1].max(), np.max(want[1] + want[2]), rtol=1e-12)
    np.testing.assert_allclose(band[:, 1].min(), np.min(want[1] - want[2]), rtol=1e-12)
    # a grid factor: a mean marker with a ± 1 sd bar per value, the two controllers side by side
    _, gmean_A, _, gmean_B = lines(ax_g)
    shifts = []
    for (x, y), bars, name in ((gmean_A, ax_g.collections[0], "A"), (gmean_B, ax_g.collections[1], "B")):
        m = (c["controller"] == name) & np.isfinite(c["rms_deg"])
        shifts.append(x - [-10.0, 0.0, 10.0])
        sel = [c["rms_deg"][m & (c["err_f_angle_scale"] == g)] for g in (-0.1, 0.0, 0.1)]
        np.testing.assert_allclose(y, [v.mean() for v in sel], rtol=1e-12)
        seg = np.array(bars.get_segments())
        np.testing.assert_allclose(seg[:, 1, 1] - seg[:, 0, 1], [2 * v.std(ddof=1) for v in sel], rtol=1e-12)
    np.testing.assert_allclose(shifts[0], shifts[0][0], atol=1e-12)  # one shift per controller
    assert shifts[0][0] < 0 < shifts[1][0] and abs(shifts[0][0] + shifts[1][0]) < 1e-12
    assert ax_a.get_ylim()[0] == 0.0
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts[:2] == ["controller A", "controller B"]
    assert "binned mean ± 1 sd" in texts and "mean ± 1 sd per value" in texts
    plots.close(fig)


def test_rms_heatmap_loads_cells(study_columns):
    c = study_columns
    fig = plots.rms_heatmap_loads(c["C_deg_per_Nm"], c["f_n_hz"], c["rms_deg"], c["controller"], "C_deg_per_Nm", "f_n_hz")
    ax_A, ax_B = fig.axes[:2]
    assert ax_A.get_xlabel() == "load compliance $C$ (deg/(N·m))" and ax_A.get_ylabel() == "load natural frequency $f_n$ (Hz)"
    assert fig.axes[-1].get_ylabel() == "mean rms error (deg)"  # the colour bar
    for ax, name in ((ax_A, "A"), (ax_B, "B")):
        img = np.asarray(ax.get_images()[0].get_array())
        assert img.shape == (2, 3)
        m = (c["controller"] == name) & np.isfinite(c["rms_deg"])
        for i, fn in enumerate((1.0, 2.0)):
            for j, C in enumerate((100.0, 200.0, 400.0)):
                want = c["rms_deg"][m & (c["f_n_hz"] == fn) & (c["C_deg_per_Nm"] == C)].mean()
                np.testing.assert_allclose(img[i, j], want, rtol=1e-12)
                # the cell's mean is written in it
                (txt,) = [t for t in ax.texts if t.get_position() == (j, i)]
                assert txt.get_text() == f"{want:.2f}"
        assert ax.get_title() == f"controller {name}"
    plots.close(fig)


def test_study_figures_picks_varied_columns(study_columns):
    c = study_columns
    figs = plots.study_figures(c, ["err_a", "err_f_angle_scale"], ["C_deg_per_Nm", "zeta", "f_n_hz", "phi_nom_deg"])
    assert set(figs) == {"rms_vs_errors", "rms_loads"}
    assert sum(ax.get_visible() for ax in figs["rms_vs_errors"].axes) == 2
    # C (3 values) and f_n (2 values) vary: the heatmap is over them, C on x
    img = np.asarray(figs["rms_loads"].axes[0].get_images()[0].get_array())
    assert img.shape == (2, 3)
    one = dict(c, f_n_hz=np.ones_like(c["f_n_hz"]), err_a=np.zeros_like(c["err_a"]))
    figs = plots.study_figures(one, ["err_a"], ["C_deg_per_Nm", "zeta", "f_n_hz", "phi_nom_deg"])
    assert set(figs) == {"rms_loads"}  # no error varies; one load factor: rms against it
    assert figs["rms_loads"].axes[0].get_xlabel() == "load compliance $C$ (deg/(N·m))"
    for f in figs.values():
        plots.close(f)
