"""Figures. Every function takes plain NumPy data and returns a matplotlib
`Figure` (labelled axes, units); only this module imports matplotlib, and
only inside its functions, so importing diffmuscle never needs it.

Study plots (`diffmuscle study`):
- [`rms_against_errors`][]: rms error against each varied model error, one
  colour per controller (the trials as dots, binned means as lines).
- [`rms_heatmap_loads`][]: mean rms over two load factors, one panel per controller.
- [`study_figures`][]: both, for the columns of a study's results.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rms_against_errors", "rms_heatmap_loads", "study_figures", "close"]

_LOAD_LABELS = {
    "C_deg_per_Nm": "load compliance C (deg/(N*m))",
    "zeta": "load damping ratio zeta (-)",
    "f_n_hz": "load natural frequency f_n (Hz)",
    "phi_nom_deg": "load nominal angle phi_nom (deg)",
}


def _figure(**kw):
    from matplotlib.figure import Figure

    return Figure(**kw)


def close(fig) -> None:
    """Release a figure's memory (figures here are not registered with pyplot)."""
    fig.clear()


def _error_label(name: str, unit: str, absolute: bool) -> str:
    key = name[len("err_") :] if name.startswith("err_") else name
    if absolute or unit in ("us",) and key == "recruitment_shift_us":
        return f"error in {key}, plant - model ({unit})"
    return f"relative error in {key}, plant/model - 1 (-)"


def _binned_mean(x: np.ndarray, y: np.ndarray, n_bins: int = 12):
    ux = np.unique(x)
    if ux.size <= n_bins:
        return ux, np.array([np.nanmean(y[x == v]) for v in ux])
    edges = np.quantile(x, np.linspace(0, 1, n_bins + 1))
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, n_bins - 1)
    centres = np.array([x[which == b].mean() if np.any(which == b) else np.nan for b in range(n_bins)])
    means = np.array([np.nanmean(y[which == b]) if np.any(which == b) else np.nan for b in range(n_bins)])
    return centres, means


def rms_against_errors(
    errors: dict[str, np.ndarray],
    rms_deg: np.ndarray,
    controller: np.ndarray,
    units: dict[str, str] | None = None,
    absolute: dict[str, bool] | None = None,
    max_points: int = 4000,
):
    """rms error (deg) against each model error, per controller.

    **Arguments:**
    - `errors`: column name -> error values, each shape `(n,)`.
    - `rms_deg`, `controller`: shape `(n,)` (controller names as strings).
    - `units`, `absolute`: per error column, for the axis labels.
    - `max_points`: dots drawn per panel and controller (a random subsample).

    **Returns:** a `Figure` with one panel per error.
    """
    units, absolute = units or {}, absolute or {}
    names = list(errors)
    ncol = min(3, max(1, len(names)))
    nrow = max(1, -(-len(names) // ncol))
    fig = _figure(figsize=(4.2 * ncol, 3.3 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    rng = np.random.default_rng(0)
    ctrls = list(dict.fromkeys(controller.tolist()))
    for ax, name in zip(axes, names, strict=False):
        x = np.asarray(errors[name], float)
        for i, c in enumerate(ctrls):
            m = (controller == c) & np.isfinite(rms_deg)
            xs, ys = x[m], rms_deg[m]
            if xs.size > max_points:
                pick = rng.choice(xs.size, max_points, replace=False)
                xs_d, ys_d = xs[pick], ys[pick]
            else:
                xs_d, ys_d = xs, ys
            colour = f"C{i}"
            ax.plot(xs_d, ys_d, ".", ms=2, alpha=0.3, color=colour)
            bx, by = _binned_mean(xs, ys)
            ax.plot(bx, by, "-o", ms=3, color=colour, label=c)
        ax.set_xlabel(_error_label(name, units.get(name, "-"), absolute.get(name, False)))
        ax.set_ylabel("rms error (deg)")
        ax.grid(alpha=0.3)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    if names:
        axes[0].legend(title="controller", fontsize="small")
    fig.suptitle("closed-loop rms error against model error")
    return fig


def rms_heatmap_loads(
    x: np.ndarray, y: np.ndarray, rms_deg: np.ndarray, controller: np.ndarray, x_name: str, y_name: str, n_bins: int = 8
):
    """Mean rms error (deg) over two load factors, one panel per controller.

    A factor with at most `n_bins` distinct values (a grid) is used as it
    is; a random one is binned by quantiles.

    **Returns:** a `Figure`.
    """

    def cells(v):
        u = np.unique(v)
        if u.size <= n_bins:
            return np.searchsorted(u, v), u
        edges = np.quantile(v, np.linspace(0, 1, n_bins + 1))
        idx = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, n_bins - 1)
        return idx, 0.5 * (edges[:-1] + edges[1:])

    ix, cx = cells(np.asarray(x, float))
    iy, cy = cells(np.asarray(y, float))
    ctrls = list(dict.fromkeys(controller.tolist()))
    grids = []
    for c in ctrls:
        g = np.full((cy.size, cx.size), np.nan)
        m0 = (controller == c) & np.isfinite(rms_deg)
        for a in range(cy.size):
            for b in range(cx.size):
                m = m0 & (iy == a) & (ix == b)
                if np.any(m):
                    g[a, b] = rms_deg[m].mean()
        grids.append(g)
    finite = np.concatenate([g[np.isfinite(g)] for g in grids]) if grids else np.array([])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    fig = _figure(figsize=(3.8 * len(ctrls) + 1.0, 3.4), layout="constrained")
    axes = fig.subplots(1, len(ctrls), squeeze=False).ravel()
    im = None
    for ax, c, g in zip(axes, ctrls, grids, strict=False):
        im = ax.imshow(g, origin="lower", aspect="auto", vmin=vmin, vmax=vmax, cmap="viridis")
        ax.set_xticks(range(cx.size), [f"{v:.3g}" for v in cx], rotation=45, fontsize="small")
        ax.set_yticks(range(cy.size), [f"{v:.3g}" for v in cy], fontsize="small")
        ax.set_xlabel(_LOAD_LABELS.get(x_name, x_name))
        ax.set_ylabel(_LOAD_LABELS.get(y_name, y_name))
        ax.set_title(c)
    if im is not None:
        fig.colorbar(im, ax=list(axes), label="mean rms error (deg)")
    return fig


def study_figures(
    columns: dict[str, np.ndarray],
    error_names: list[str],
    load_names: list[str],
    units: dict[str, str] | None = None,
    absolute: dict[str, bool] | None = None,
) -> dict:
    """The study's figures from its results columns: ``rms_vs_errors`` (if any
    model error varies) and ``rms_loads`` (over the two most varied load
    factors, if two vary; over one against the controllers otherwise).

    **Returns:** name -> `Figure`.
    """
    rms, ctrl = columns["rms_deg"], columns["controller"].astype(str)
    figs = {}
    varied = [e for e in error_names if np.unique(columns[e]).size > 1]
    if varied:
        figs["rms_vs_errors"] = rms_against_errors({e: columns[e] for e in varied}, rms, ctrl, units, absolute)
    loads = sorted((k for k in load_names if np.unique(columns[k]).size > 1), key=lambda k: -np.unique(columns[k]).size)
    if len(loads) >= 2:
        figs["rms_loads"] = rms_heatmap_loads(columns[loads[0]], columns[loads[1]], rms, ctrl, loads[0], loads[1])
    elif len(loads) == 1:
        figs["rms_loads"] = rms_against_errors({loads[0]: columns[loads[0]]}, rms, ctrl)
        figs["rms_loads"].axes[0].set_xlabel(_LOAD_LABELS.get(loads[0], loads[0]))
    return figs


# --------------------------------------------------------------------------- trials, fits, factors, controllers
#
# The figures of the paper (Figs. 7, 9d, 10, 11-14) and of the data. They take
# the library's objects (Trial, MuscleParams, ClosedLoopTrial); the numerics
# they need (a teacher-forced simulation, a burst on the continuous plant) are
# done by the library's own functions, imported inside each function so that
# importing this module stays cheap.

__all__ += [
    "plot_trial",
    "plot_fit",
    "plot_velocity_torque",
    "plot_angle_torque",
    "plot_burst_responses",
    "plot_controller_trial",
    "burst_input",
    "delayed_reference",
]

_STIM_LABEL = {"pulse_width_us": "pulse width (us)", "u": "recruitment u (-)"}


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _stimulation(trial) -> tuple[np.ndarray, str]:
    if trial.pulse_width_us is not None:
        return _np(trial.pulse_width_us), _STIM_LABEL["pulse_width_us"]
    return _np(trial.u), _STIM_LABEL["u"]


def plot_trial(trial, simulated=None):
    """One trial: stimulation, torque and angle against time.

    **Arguments:**
    - `trial`: a [`Trial`][diffmuscle.experiment.Trial] (recorded or simulated).
    - `simulated`: optionally the same trial simulated (e.g.
      ``simulate_trial(params, trial)``), drawn dashed over the torque and,
      for load trials, the angle (imposed angles are the same by construction).

    **Returns:** a `Figure` with three panels sharing the time axis (s):
    stimulation (pulse width in us, or u), torque (N*m), angle (deg).

    ```python
    fig = plot_trial(trial, simulate_trial(params, trial))
    fig.savefig("trial.png")
    ```
    """
    t = _np(trial.t_s)
    stim, stim_label = _stimulation(trial)
    fig = _figure(figsize=(7.0, 6.0), layout="constrained")
    ax_s, ax_m, ax_a = fig.subplots(3, 1, sharex=True)
    ax_s.step(t, stim, where="post", color="C0", label="stimulation")
    ax_s.set_ylabel(stim_label)
    ax_m.plot(t, _np(trial.torque_Nm), color="C0", label="recorded" if simulated is not None else trial.name)
    ax_a.plot(t, _np(trial.angle_deg), color="C0", label="recorded" if simulated is not None else trial.name)
    if simulated is not None:
        if simulated.n_samples != trial.n_samples:
            raise ValueError(f"trial {trial.name!r}: simulated has {simulated.n_samples} samples, recorded {trial.n_samples}")
        ax_m.plot(_np(simulated.t_s), _np(simulated.torque_Nm), "--", color="C1", label="simulated")
        if trial.protocol == "load":
            ax_a.plot(_np(simulated.t_s), _np(simulated.angle_deg), "--", color="C1", label="simulated")
        ax_m.legend(fontsize="small")
    ax_m.set_ylabel("torque (N*m)")
    ax_a.set_ylabel("angle (deg)")
    ax_a.set_xlabel("time (s)")
    for ax in (ax_s, ax_m, ax_a):
        ax.grid(alpha=0.3)
    fig.suptitle(f"{trial.name} ({trial.protocol})")
    return fig


def plot_fit(experiment, params, trials: list[str] | None = None, max_columns: int = 3):
    """Recorded torque and the model's teacher-forced torque, with residuals, per trial.

    The model's torque is computed from each trial's *recorded* angle and
    stimulation, as in the imposed protocol (`simulate_imposed`; load trials
    too), which is what the identification fits (MODEL.md, "Stability").

    **Arguments:**
    - `experiment`: an [`Experiment`][diffmuscle.experiment.Experiment].
    - `params`: the fitted [`MuscleParams`][].
    - `trials`: names of the trials to draw (default all, in file order).
    - `max_columns`: trials per row of the grid.

    **Returns:** a `Figure`; per trial a torque panel (N*m; data solid, model
    dashed) above a residual panel (model - data, N*m), against time (s).
    The title of each torque panel gives the rms residual.

    ```python
    fig = plot_fit(experiment, result.params, trials=["load_burst_C200_z1_f2"])
    ```
    """
    import jax.numpy as jnp

    from .simulate import simulate_imposed

    chosen = list(experiment.trials) if trials is None else [experiment.trial(n) for n in trials]
    if not chosen:
        raise ValueError("plot_fit: no trials to draw")
    ncol = min(max_columns, len(chosen))
    nrow = -(-len(chosen) // ncol)
    fig = _figure(figsize=(4.2 * ncol, 4.0 * nrow), layout="constrained")
    axes = fig.subplots(2 * nrow, ncol, squeeze=False, gridspec_kw={"height_ratios": [2.0, 1.0] * nrow})
    for i, trial in enumerate(chosen):
        r, c = divmod(i, ncol)
        ax_m, ax_r = axes[2 * r, c], axes[2 * r + 1, c]
        out = simulate_imposed(params, jnp.asarray(trial.angle_deg), trial.recruitment(params))
        t, data, model = _np(trial.t_s), _np(trial.torque_Nm), _np(out.torque_Nm)
        res = model - data
        rms = float(np.sqrt(np.nanmean(res**2)))
        ax_m.plot(t, data, color="C0", label="data")
        ax_m.plot(t, model, "--", color="C1", label="model (teacher-forced)")
        ax_m.set_title(f"{trial.name}: rms {rms:.3g} N*m", fontsize="small")
        ax_m.set_ylabel("torque (N*m)")
        ax_r.plot(t, res, color="C3")
        ax_r.axhline(0.0, color="k", lw=0.5)
        ax_r.set_ylabel("residual (N*m)")
        ax_r.set_xlabel("time (s)")
        for ax in (ax_m, ax_r):
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize="small")
    for j in range(len(chosen), nrow * ncol):
        r, c = divmod(j, ncol)
        axes[2 * r, c].set_visible(False)
        axes[2 * r + 1, c].set_visible(False)
    return fig


def plot_velocity_torque(
    points_velocity_deg_per_s,
    points_fv,
    two_line=None,
    dynamic=None,
    velocity_range_deg_per_s: tuple[float, float] | None = None,
    n: int = 401,
):
    """The velocity factor (Fig. 10): the (velocity, f_velocity) points of
    eq. (18) with the two-line and the dynamic forms.

    **Arguments:**
    - `points_velocity_deg_per_s`, `points_fv`: the points, shape `(P,)`
      (e.g. `ClassicalResult.points`); may be empty.
    - `two_line`: a [`TwoLine`][] factor, drawn as ``fv(v)`` (1 for v <= 0).
    - `dynamic`: a [`Dynamic`][] factor, drawn as its two limits: above the
      threshold the line ``max(h1 - h2*v, 0)``; at or below it ``fv`` recovers
      from h1 (just after a fast movement, s = 0) to 1 (s -> inf) with time
      constant tau: both ends are drawn, with the threshold as a vertical line.
    - `velocity_range_deg_per_s`: the v axis (default: the points' range and
      the lines' meeting point, with a margin).

    **Returns:** a `Figure`: velocity (deg/s) against velocity factor (-).
    """
    v_pts, fv_pts = _np(points_velocity_deg_per_s).ravel(), _np(points_fv).ravel()
    if v_pts.shape != fv_pts.shape:
        raise ValueError(f"points: {v_pts.shape[0]} velocities but {fv_pts.shape[0]} factors")
    if velocity_range_deg_per_s is None:
        ends = [0.0, 20.0] + ([float(v_pts.min()), float(v_pts.max())] if v_pts.size else [])
        if two_line is not None:
            h1, h2, h3 = (float(x) for x in (two_line.h1, two_line.h2_s_per_deg, two_line.h3_s_per_deg))
            if h3 > h2:
                ends.append(2.0 * (1.0 - h1) / (h3 - h2))
        if dynamic is not None:
            ends.append(3.0 * float(dynamic.thr_deg_per_s))
        lo, hi = min(ends), max(ends)
        pad = 0.05 * (hi - lo)
        velocity_range_deg_per_s = (lo - pad, hi + pad)
    v = np.linspace(*velocity_range_deg_per_s, n)
    fig = _figure(figsize=(6.0, 4.2), layout="constrained")
    ax = fig.subplots()
    if v_pts.size:
        ax.plot(v_pts, fv_pts, ".", ms=3, alpha=0.5, color="0.4", label="points (18)")
    if two_line is not None:
        h1, h2, h3 = (float(x) for x in (two_line.h1, two_line.h2_s_per_deg, two_line.h3_s_per_deg))
        fv = np.where(v <= 0.0, 1.0, np.maximum(np.maximum(1.0 - h3 * v, h1 - h2 * v), 0.0))
        ax.plot(v, fv, color="C0", label="two-line")
    if dynamic is not None:
        h1, h2, thr = (float(x) for x in (dynamic.h1, dynamic.h2_s_per_deg, dynamic.thr_deg_per_s))
        above = v > thr
        ax.plot(v[above], np.maximum(h1 - h2 * v[above], 0.0), color="C1", label="dynamic, v > thr")
        ax.plot(v[~above], np.ones(int((~above).sum())), "--", color="C1", label="dynamic, v <= thr, s -> inf")
        ax.plot(v[~above], np.full(int((~above).sum()), h1), ":", color="C1", label="dynamic, v <= thr, s = 0")
        ax.axvline(thr, color="C1", lw=0.8, alpha=0.6)
    ax.set_xlabel("angular velocity (deg/s)")
    ax.set_ylabel("velocity factor f_velocity (-)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("velocity-torque relation (Fig. 10)")
    return fig


def plot_angle_torque(
    params_list, labels: list[str], points=None, angle_range_deg: tuple[float, float] | None = None, n: int = 301
):
    """The angle-torque relations f_angle (Fig. 9d) of several parameter sets.

    **Arguments:**
    - `params_list`: [`MuscleParams`][] (or bare [`FAngle`][]s), one curve each.
    - `labels`: one per curve.
    - `points`: optional ``(angle_deg, torque_Nm)`` arrays, shape `(P,)` each
      (e.g. the estimates of eqs. 16, 17), drawn as dots.
    - `angle_range_deg`: the angle axis (default the knots' span plus 10 deg
      each side, where f_angle is constant).

    **Returns:** a `Figure`: angle (deg) against maximal active torque (N*m),
    the knots marked.
    """
    if len(params_list) != len(labels):
        raise ValueError(f"{len(params_list)} parameter sets but {len(labels)} labels")
    curves = [getattr(p, "f_angle", p) for p in params_list]
    if angle_range_deg is None:
        ends = [float(np.min(_np(fa.angle_deg))) for fa in curves] + [float(np.max(_np(fa.angle_deg))) for fa in curves]
        if points is not None and _np(points[0]).size:
            ends += [float(_np(points[0]).min()), float(_np(points[0]).max())]
        angle_range_deg = (min(ends) - 10.0, max(ends) + 10.0) if ends else (70.0, 140.0)
    ang = np.linspace(*angle_range_deg, n)
    fig = _figure(figsize=(6.0, 4.2), layout="constrained")
    ax = fig.subplots()
    for i, (fa, label) in enumerate(zip(curves, labels, strict=True)):
        kx, ky = _np(fa.angle_deg), _np(fa.torque_Nm)
        ax.plot(ang, np.interp(ang, kx, ky), color=f"C{i}", label=label)
        ax.plot(kx, ky, "o", ms=4, color=f"C{i}")
    if points is not None:
        ax.plot(_np(points[0]), _np(points[1]), ".", ms=4, color="0.3", alpha=0.6, label="points (16, 17)")
    ax.set_xlabel("joint angle (deg)")
    ax.set_ylabel("f_angle: maximal active torque (N*m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("angle-torque relation (Fig. 9d)")
    return fig


def _load_label(spec: dict) -> str:
    if "zeta" in spec:
        return f"C={spec['C_deg_per_Nm']:g} deg/(N*m), zeta={spec['zeta']:g}, f_n={spec['f_n_hz']:g} Hz"
    if "I_Nm_s2_per_deg" in spec:
        return f"I={spec['I_Nm_s2_per_deg']:.3g}, B={spec['B_Nm_s_per_deg']:.3g}, C={spec['C_deg_per_Nm']:g}"
    return ", ".join(f"{k}={v:.3g}" for k, v in spec.items() if k != "transform")


def burst_input(
    params, pulse_width_us: float | None = None, rest_before_s: float = 1.0, duration_s: float = 5.0, rest_after_s: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """The stimulation of a burst: ``(t_s, pulse_width_us)``, shape `(N,)`
    each; 0 us (no stimulation) outside the burst, `pulse_width_us` (default
    the recruitment's saturation, its last knot) for `duration_s` after
    `rest_before_s`."""
    T = float(params.T_sp_s)
    n_before, n_on, n_after = (int(round(s / T)) for s in (rest_before_s, duration_s, rest_after_s))
    pw = float(np.max(_np(params.recruitment.pulse_width_us))) if pulse_width_us is None else float(pulse_width_us)
    stim = np.concatenate([np.zeros(n_before), np.full(n_on, pw), np.zeros(n_after)])
    return T * np.arange(stim.size), stim


def plot_burst_responses(
    params,
    loads: list[dict],
    *,
    pulse_width_us: float | None = None,
    rest_before_s: float = 1.0,
    duration_s: float = 5.0,
    rest_after_s: float = 2.0,
    n_sub: int = 10,
    labels: list[str] | None = None,
):
    """Burst responses against several loads on the continuous plant (Fig. 7).

    **Arguments:**
    - `params`: a [`MuscleParams`][].
    - `loads`: experiment.json load objects with (C, zeta, f_n, phi_nom) or
      (I, B, C, phi_nom), e.g. `protocols.PAPER_LOADS`.
    - `pulse_width_us`, `rest_before_s`, `duration_s`, `rest_after_s`: the
      burst (see [`burst_input`][]; default maximal, 1 s + 5 s + 2 s).
    - `n_sub`: continuous-plant substeps per stimulus period.
    - `labels`: one per load (default the load's values).

    **Returns:** a `Figure` with the stimulation (us), the angle (deg) and the
    torque (N*m) against time (s), one colour per load. Each load is one
    jitted scan; loads of the same kind compile once.
    """
    import jax.numpy as jnp

    from .experiment import load_from_spec
    from .plant import ContinuousPlant
    from .simulate import simulate_load

    if not loads:
        raise ValueError("plot_burst_responses: give at least one load")
    labels = [_load_label(s) for s in loads] if labels is None else list(labels)
    if len(labels) != len(loads):
        raise ValueError(f"{len(loads)} loads but {len(labels)} labels")
    t, pw = burst_input(params, pulse_width_us, rest_before_s, duration_s, rest_after_s)
    u = params.recruitment(jnp.asarray(pw))
    plant = ContinuousPlant(n_sub)
    fig = _figure(figsize=(7.0, 6.5), layout="constrained")
    ax_s, ax_a, ax_m = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [1.0, 2.0, 2.0]})
    ax_s.step(t, pw, where="post", color="k")
    ax_s.set_ylabel("pulse width (us)")
    for i, (spec, label) in enumerate(zip(loads, labels, strict=True)):
        out = simulate_load(params, load_from_spec(spec), u, plant)
        ax_a.plot(t, _np(out.angle_deg), color=f"C{i}", label=label)
        ax_m.plot(t, _np(out.torque_Nm), color=f"C{i}", label=label)
    ax_a.set_ylabel("angle (deg)")
    ax_m.set_ylabel("torque (N*m)")
    ax_m.set_xlabel("time (s)")
    ax_a.legend(fontsize="x-small")
    for ax in (ax_s, ax_a, ax_m):
        ax.grid(alpha=0.3)
    fig.suptitle(f"burst responses, continuous plant (n_sub={n_sub}) (Fig. 7)")
    return fig


def delayed_reference(reference_deg, delay: int = 2) -> np.ndarray:
    """``r_{k-delay}`` with ``r_j = r_0`` for j < 0 (the reference the paper's
    controllers are scored against), shape `(N,)`."""
    r = _np(reference_deg)
    return np.concatenate([np.full(min(delay, r.size), r[0]), r[: max(r.size - delay, 0)]])


def plot_controller_trial(result, T_sp_s: float = 0.1, title: str | None = None):
    """A closed-loop trial (Figs. 11-14): stimulation, torque, and the angle
    against the delayed reference ``r_{k-2}``.

    **Arguments:**
    - `result`: a [`ClosedLoopTrial`][diffmuscle.control.ClosedLoopTrial]
      (one trial: arrays of shape `(N,)`).
    - `T_sp_s`: the sample period (s), for the time axis.
    - `title`: the figure's title (default none); the rms error is added.

    **Returns:** a `Figure` with three panels against time (s): u (-) with
    the pulse width (us) on a second axis, torque (N*m), angle (deg) with
    ``r_{k-2}`` (and r_k, thin).
    """
    phi = _np(result.angle_deg)
    if phi.ndim != 1:
        raise ValueError(f"plot_controller_trial draws one trial; got angle_deg of shape {phi.shape} (index the batch first)")
    t = float(T_sp_s) * np.arange(phi.size)
    r = _np(result.reference_deg)
    fig = _figure(figsize=(7.0, 6.5), layout="constrained")
    ax_u, ax_m, ax_a = fig.subplots(3, 1, sharex=True)
    ax_u.step(t, _np(result.u), where="post", color="C0", label="u")
    ax_u.set_ylabel("u (-)", color="C0")
    ax_u.set_ylim(-0.05, 1.05)
    ax_pw = ax_u.twinx()
    ax_pw.step(t, _np(result.pulse_width_us), where="post", color="C2", lw=0.8, alpha=0.7, label="pulse width")
    ax_pw.set_ylabel("pulse width (us)", color="C2")
    ax_m.plot(t, _np(result.torque_Nm), color="C0")
    ax_m.set_ylabel("torque (N*m)")
    ax_a.plot(t, r, color="0.6", lw=0.8, label="r_k")
    ax_a.plot(t, delayed_reference(r, 2), "--", color="k", label="r_{k-2}")
    ax_a.plot(t, phi, color="C3", label="angle")
    ax_a.set_ylabel("angle (deg)")
    ax_a.set_xlabel("time (s)")
    ax_a.legend(fontsize="small")
    for ax in (ax_u, ax_m, ax_a):
        ax.grid(alpha=0.3)
    rms = f"rms error {float(np.asarray(result.rms_deg)):.3g} deg"
    fig.suptitle(f"{title}: {rms}" if title else rms)
    return fig
