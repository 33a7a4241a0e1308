"""Figures. Every function takes plain NumPy data (or the library's objects)
and returns a matplotlib `Figure` with labelled axes, unit symbols (µs, N·m,
deg/s) and mathtext symbols ($\\varphi$, $r_{k-2}$); only this module imports
matplotlib, and only inside its functions, so importing diffmuscle never
needs it.

Style: every figure function draws inside ``matplotlib.rc_context(STYLE)``
(one small dict of sizes, fonts and output settings) and `save_figure`
writes inside it too; the global rcParams are never changed.

Output: `save_figure` / `save_figures` write a figure in one or more of
`diffmuscle.outputs.FIGURE_FORMATS` (PNG, and the vector PDF and SVG), each
file atomically; `encode_figure` / `encode_figures` give the same bytes
without writing them (a figure encoded in one thread, written in another:
`write_encoded`); `diffmuscle.outputs.add_format_argument` gives a command
its ``--format`` option (there, so that ``--help`` imports no NumPy).

Study plots (`diffmuscle study`):
- [`rms_against_errors`][]: rms error against each varied model error, one
  colour per controller (the trials as dots; the mean and its spread per bin).
- [`rms_heatmap_loads`][]: mean rms over two load factors, one panel per controller.
- [`study_figures`][]: both, for the columns of a study's results.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

__all__ = [
    "STYLE",
    "encode_figure",
    "encode_figures",
    "save_figure",
    "save_figures",
    "write_encoded",
    "rms_against_errors",
    "rms_heatmap_loads",
    "study_figures",
    "close",
]

# --------------------------------------------------------------------------- style and output

# One style for every figure: journal-sized fonts, light grid, no top/right
# frame, DejaVu Sans (it has µ, ·, ≤ and the mathtext glyphs), output that is
# the same byte for byte from run to run (svg.hashsalt, no dates below).
STYLE: dict = {
    "font.family": "DejaVu Sans",
    "mathtext.fontset": "dejavusans",
    "font.size": 9.0,
    "axes.titlesize": 9.0,
    "axes.labelsize": 9.0,
    "figure.titlesize": 10.0,
    "legend.fontsize": 8.0,
    "xtick.labelsize": 8.0,
    "ytick.labelsize": 8.0,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "axes.linewidth": 0.8,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "lines.linewidth": 1.3,
    "lines.markersize": 4.0,
    "legend.frameon": False,
    "axes.unicode_minus": True,
    "image.cmap": "viridis",
    "svg.fonttype": "path",
    "svg.hashsalt": "diffmuscle",
    "pdf.fonttype": 42,
}
_TICKS = {"direction": "out", "length": 3.0, "width": 0.8, "labelsize": STYLE["xtick.labelsize"]}

# no creation date in the vector files, so a rerun writes the same bytes
_METADATA = {"png": None, "pdf": {"CreationDate": None}, "svg": {"Date": None}}


def _rc():
    import matplotlib as mpl

    return mpl.rc_context(STYLE)


def _styled(fn):
    """Draw `fn`'s figure inside `STYLE`. Tick labels are made when a figure
    is drawn, not when it is built, so their size and direction are set on
    every axis here: a figure drawn later (a notebook) looks the same."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with _rc():
            fig = fn(*args, **kwargs)
            for ax in fig.axes:
                ax.tick_params(which="both", **_TICKS)
        return fig

    return wrapper


def _figure(**kw):
    from matplotlib.figure import Figure

    return Figure(**kw)


def close(fig) -> None:
    """Release a figure's memory (figures here are not registered with pyplot)."""
    fig.clear()


def encode_figure(fig, formats: Iterable[str] = ("png",), dpi: float = 150) -> dict[str, bytes]:
    """`fig` encoded in each of `formats` (`diffmuscle.outputs.FIGURE_FORMATS`),
    in the figures' style: ``{format: bytes}``, what `save_figure` writes.
    `dpi`: of the PNG and of the rasterised dots in the vector files."""
    from io import BytesIO

    from .outputs import FIGURE_FORMATS

    formats = tuple(formats)
    bad = [f for f in formats if f not in FIGURE_FORMATS]
    if bad:
        raise ValueError(f"figure format {bad[0]!r}: expected one of {', '.join(FIGURE_FORMATS)}")
    encoded = {}
    with _rc():
        for fmt in formats:
            buffer = BytesIO()
            fig.savefig(buffer, format=fmt, dpi=dpi, metadata=_METADATA[fmt])
            encoded[fmt] = buffer.getvalue()
    return encoded


def write_encoded(encoded: dict[str, dict[str, bytes]], folder: str | os.PathLike) -> list[Path]:
    """Write ``{name: {format: bytes}}`` (`encode_figure`'s, by figure name)
    as ``folder/name.<format>``, each file atomically. **Returns:** the paths."""
    from .outputs import atomic_file

    paths = []
    for name, by_format in encoded.items():
        for fmt, data in by_format.items():
            path = Path(folder) / f"{name}.{fmt}"
            with atomic_file(path) as tmp:
                tmp.write_bytes(data)
            paths.append(path)
    return paths


def save_figure(fig, folder: str | os.PathLike, name: str, formats: Iterable[str] = ("png",), dpi: float = 150) -> list[Path]:
    """Write `fig` as ``folder/name.<format>`` for each of `formats`
    (`diffmuscle.outputs.FIGURE_FORMATS`), each file atomically, in the
    figures' style (`encode_figure`). `dpi`: of the PNG and of the rasterised
    dots in the vector files. **Returns:** the paths written."""
    return write_encoded({name: encode_figure(fig, formats, dpi)}, folder)


def save_figures(figs: dict, folder: str | os.PathLike, formats: Iterable[str] = ("png",), dpi: float = 150) -> list[Path]:
    """`save_figure` for each ``name -> Figure`` of `figs`, closing each once
    written. **Returns:** every path written."""
    return write_encoded(encode_figures(figs, formats, dpi), folder)


def encode_figures(figs: dict, formats: Iterable[str] = ("png",), dpi: float = 150) -> dict[str, dict[str, bytes]]:
    """`encode_figure` for each ``name -> Figure`` of `figs`, closing each once
    encoded: ``{name: {format: bytes}}``."""
    formats = tuple(formats)
    encoded = {}
    for name, fig in figs.items():
        try:
            encoded[name] = encode_figure(fig, formats, dpi)
        finally:
            close(fig)
    return encoded


# --------------------------------------------------------------------------- labels

# ASCII units (the library's field names, ERROR_KEYS) -> what a figure shows
_UNIT_SYMBOLS = {"us": "µs", "N*m": "N·m", "Nm": "N·m", "deg/(N*m)": "deg/(N·m)", "-": "", "": ""}

# model-error keys -> their symbols
_SYMBOLS = {
    "a": "$a$",
    "tau_s": r"$\tau$",
    "thr_deg_per_s": r"$v_\mathrm{thr}$",
    "h1": "$h_1$",
    "h2_s_per_deg": "$h_2$",
    "h3_s_per_deg": "$h_3$",
    "M_p0_Nm": r"$M_\mathrm{p0}$",
    "C_p_deg_per_Nm": r"$C_\mathrm{p}$",
    "f_angle_scale": r"$f_\varphi$ scale",
    "recruitment_shift_us": "recruitment shift",
    "load_C_deg_per_Nm": "load $C$",
    "load_zeta": r"load $\zeta$",
    "load_f_n_hz": "load $f_n$",
    "load_phi_nom_deg": r"load $\varphi_\mathrm{nom}$",
}

_LOAD_LABELS = {
    "C_deg_per_Nm": "load compliance $C$ (deg/(N·m))",
    "zeta": r"load damping ratio $\zeta$",
    "f_n_hz": "load natural frequency $f_n$ (Hz)",
    "phi_nom_deg": r"load nominal angle $\varphi_\mathrm{nom}$ (deg)",
}

_ANGLE = r"joint angle $\varphi$ (deg)"
_TORQUE = "torque $M$ (N·m)"
_PULSE = "pulse width (µs)"
_TIME = "time (s)"


def _unit(unit: str) -> str:
    """`unit` (ASCII) as a figure shows it: `` (N·m)``, or empty if dimensionless."""
    shown = _UNIT_SYMBOLS.get(unit, unit)
    return f" ({shown})" if shown else ""


def _plain(text) -> str:
    """A user's name (a trial, a controller) shown as written: its ``$`` not mathtext."""
    return str(text).replace("$", r"\$")


def _error_axis(name: str, unit: str, absolute: bool) -> tuple[str, float]:
    """The x label and scale of a model-error column: an absolute error in its
    unit, a relative one (plant/model - 1) in %."""
    key = name[len("err_") :] if name.startswith("err_") else name
    sym = _SYMBOLS.get(key, _plain(key))
    if absolute:
        return f"error in {sym}\nplant − model{_unit(unit)}", 1.0
    return f"relative error in {sym}\nplant/model − 1 (%)", 100.0


# --------------------------------------------------------------------------- study plots


def _by_value(n_values: int, n_trials: float) -> bool:
    """Whether `n_trials` trials over `n_values` distinct values are a grid
    (or a few draws shared by many trials): 3 trials per value or more."""
    return n_values * 3 <= n_trials


def binned_stats(
    x, y, n_bins: int | None = None, by_value: bool | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard deviation of `y` over bins of `x` (NaN in `y` left out).

    One bin per distinct `x` when the values repeat (a grid, or a few random
    draws shared by many trials: at least 3 trials per value on average;
    `by_value` forces the choice); otherwise `n_bins` quantile bins of about
    equal counts (default ``n // 30`` within 3..12, so every bin holds about
    30 trials or more).

    **Returns:** ``(centre, mean, sd, count)``, each shape `(B,)` over the
    non-empty bins in increasing `x`: the centre is the mean `x` of the bin,
    sd the sample standard deviation (0 for a single trial).
    """
    x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if x.size == 0:
        return (np.zeros(0),) * 4
    ux, which = np.unique(x, return_inverse=True)
    if not (_by_value(ux.size, x.size) if by_value is None else by_value):
        nb = int(np.clip(x.size // 30, 3, 12)) if n_bins is None else int(n_bins)
        edges = np.quantile(x, np.linspace(0.0, 1.0, nb + 1))
        which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, nb - 1)
    count = np.bincount(which)
    full = count > 0
    n = count[full].astype(float)
    centre = np.bincount(which, x)[full] / n
    mean = np.bincount(which, y)[full] / n
    dev2 = np.bincount(which, (y - mean[np.cumsum(full)[which] - 1]) ** 2)[full]
    sd = np.sqrt(dev2 / np.maximum(n - 1.0, 1.0))
    return centre, mean, sd, count[full]


@_styled
def _rms_panels(panels: list[tuple[str, np.ndarray]], rms_deg, controller, max_points: int, title: str | None):
    """rms error against each ``(x label, x)`` panel, one colour per controller."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    rms_deg = np.asarray(rms_deg, float)
    controller = np.asarray(controller).astype(str)
    ncol = min(3, max(1, len(panels)))
    nrow = max(1, -(-len(panels) // ncol))
    fig = _figure(figsize=(2.9 * ncol + 0.9, 2.5 * nrow + 0.4), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False, sharey=True).ravel()
    rng = np.random.default_rng(0)
    ctrls = list(dict.fromkeys(controller.tolist()))
    binned_any = grouped_any = False
    for ax, (label, x) in zip(axes, panels, strict=False):
        x = np.asarray(x, float)
        ux = np.unique(x[np.isfinite(x)])
        grouped = _by_value(ux.size, x.size / max(1, len(ctrls)))
        span = float(ux[-1] - ux[0]) if ux.size > 1 else 1.0
        width = min(0.6 * span / max(ux.size - 1, 1), 0.05 * span)  # of the controllers' group at one value
        for i, c in enumerate(ctrls):
            m = (controller == c) & np.isfinite(rms_deg) & np.isfinite(x)
            xs, ys = x[m], rms_deg[m]
            colour = f"C{i}"
            centre, mean, sd, _ = binned_stats(xs, ys, by_value=grouped)
            # trials sharing one x value: the controllers side by side, not on top of each other
            shift = width * ((i + 0.5) / len(ctrls) - 0.5) if grouped else 0.0
            pick = rng.choice(xs.size, max_points, replace=False) if xs.size > max_points else slice(None)
            ax.plot(xs[pick] + shift, ys[pick], ".", ms=2.0, alpha=0.3, color=colour, rasterized=True, label="_trials")
            if grouped:
                grouped_any = True
                ax.vlines(centre + shift, mean - sd, mean + sd, color=colour, lw=1.2)
                ax.plot(centre + shift, mean, "o", ms=4.0, color=colour, label=_plain(c))
            else:
                binned_any = True
                ax.fill_between(centre, mean - sd, mean + sd, color=colour, alpha=0.18, lw=0)
                ax.plot(centre, mean, "-", color=colour, label=_plain(c))
        ax.set_xlabel(label)
        if ax.get_subplotspec().is_first_col():
            ax.set_ylabel("rms error (deg)")
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    if panels:
        axes[0].set_ylim(bottom=0.0)  # once every panel holds its data: the shared top fits them all
        handles = [Line2D([], [], color=f"C{i}", label=f"controller {_plain(c)}") for i, c in enumerate(ctrls)]
        if binned_any:
            handles.append(Patch(color="0.5", alpha=0.3, label="binned mean ± 1 sd"))
        if grouped_any:
            handles.append(Line2D([], [], color="0.4", marker="o", ms=4.0, label="mean ± 1 sd per value"))
        handles.append(Line2D([], [], color="0.4", marker=".", ls="", alpha=0.5, label="trials"))
        fig.legend(handles=handles, loc="outside right upper")
    if title:
        fig.suptitle(title)
    return fig


def rms_against_errors(
    errors: dict[str, np.ndarray],
    rms_deg: np.ndarray,
    controller: np.ndarray,
    units: dict[str, str] | None = None,
    absolute: dict[str, bool] | None = None,
    max_points: int = 4000,
):
    """rms error (deg) against each model error, per controller.

    Each panel shows the trials as dots and, per controller, the mean rms
    and its spread (± 1 sd) over bins of the error (see `binned_stats`): a
    line with a band for an error drawn per trial; a marker with a bar per
    value for a grid or for a few draws shared by many trials (no line:
    neighbouring values are different plants, not a trend; the controllers
    are then drawn side by side, shifted a little along x).

    **Arguments:**
    - `errors`: column name (``err_<key>``) -> error values, each shape `(n,)`.
    - `rms_deg`, `controller`: shape `(n,)` (controller names as strings).
    - `units`, `absolute`: per error column, its unit (ASCII, as in the
      library's names: ``"N*m"``, ``"us"``) and whether it is absolute
      (plant - model, in the unit) or relative (plant/model - 1, drawn in %).
    - `max_points`: dots drawn per panel and controller (a random subsample).

    **Returns:** a `Figure` with one panel per error and one legend.
    """
    units, absolute = units or {}, absolute or {}
    panels = []
    for name, x in errors.items():
        label, scale = _error_axis(name, units.get(name, "-"), absolute.get(name, False))
        panels.append((label, scale * np.asarray(x, float)))
    return _rms_panels(panels, rms_deg, controller, max_points, "closed-loop rms error against model error")


@_styled
def rms_heatmap_loads(
    x: np.ndarray, y: np.ndarray, rms_deg: np.ndarray, controller: np.ndarray, x_name: str, y_name: str, n_bins: int = 8
):
    """Mean rms error (deg) over two load factors, one panel per controller,
    each cell's mean written in it.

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
    rms_deg = np.asarray(rms_deg, float)
    controller = np.asarray(controller).astype(str)
    ctrls = list(dict.fromkeys(controller.tolist()))
    ok = np.isfinite(rms_deg)
    grids = []
    for c in ctrls:
        m = (controller == c) & ok
        cell = iy[m] * cx.size + ix[m]
        n = np.bincount(cell, minlength=cy.size * cx.size).astype(float)
        s = np.bincount(cell, rms_deg[m], minlength=cy.size * cx.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            grids.append(np.where(n > 0, s / np.where(n > 0, n, 1.0), np.nan).reshape(cy.size, cx.size))
    finite = np.concatenate([g[np.isfinite(g)] for g in grids]) if grids else np.array([])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    fig = _figure(figsize=(2.6 * len(ctrls) + 1.2, 2.9), layout="constrained")
    axes = fig.subplots(1, len(ctrls), squeeze=False, sharey=True).ravel()
    im = None
    mid = 0.5 * (vmin + vmax)
    for ax, c, g in zip(axes, ctrls, grids, strict=False):
        im = ax.imshow(g, origin="lower", aspect="auto", vmin=vmin, vmax=vmax, cmap="viridis")
        ax.grid(False)
        ax.set_xticks(range(cx.size), [f"{v:.3g}" for v in cx], rotation=0 if cx.size <= 5 else 45)
        ax.set_yticks(range(cy.size), [f"{v:.3g}" for v in cy])
        for a in range(cy.size):
            for b in range(cx.size):
                if np.isfinite(g[a, b]):
                    ax.text(b, a, f"{g[a, b]:.2f}", ha="center", va="center", fontsize=7, color="k" if g[a, b] > mid else "w")
        ax.set_xlabel(_LOAD_LABELS.get(x_name, _plain(x_name)))
        ax.set_title(f"controller {_plain(c)}")
    axes[0].set_ylabel(_LOAD_LABELS.get(y_name, _plain(y_name)))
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
        label = _LOAD_LABELS.get(loads[0], _plain(loads[0]))
        figs["rms_loads"] = _rms_panels([(label, columns[loads[0]])], rms, ctrl, 4000, None)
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
    "binned_stats",
]

_STIM_LABEL = {"pulse_width_us": _PULSE, "u": "recruitment $u$"}


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _stimulation(trial) -> tuple[np.ndarray, str]:
    if trial.pulse_width_us is not None:
        return _np(trial.pulse_width_us), _STIM_LABEL["pulse_width_us"]
    return _np(trial.u), _STIM_LABEL["u"]


@_styled
def plot_trial(trial, simulated=None):
    """One trial: stimulation, torque and angle against time.

    **Arguments:**
    - `trial`: a [`Trial`][diffmuscle.experiment.Trial] (recorded or simulated).
    - `simulated`: optionally the same trial simulated (e.g.
      ``simulate_trial(params, trial)``), drawn dashed over the torque and,
      for load trials, the angle (imposed angles are the same by construction).

    **Returns:** a `Figure` with three panels sharing the time axis (s):
    stimulation (pulse width in µs, or u), torque (N·m), angle (deg).

    ```python
    fig = plot_trial(trial, simulate_trial(params, trial))
    save_figure(fig, "figures", "trial", ("png", "pdf"))
    ```
    """
    t = _np(trial.t_s)
    stim, stim_label = _stimulation(trial)
    fig = _figure(figsize=(6.0, 5.0), layout="constrained")
    ax_s, ax_m, ax_a = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [1.0, 1.6, 1.6]})
    ax_s.step(t, stim, where="post", color="k", lw=1.0, label="stimulation")
    ax_s.set_ylabel(stim_label)
    name = "recorded" if simulated is not None else _plain(trial.name)
    ax_m.plot(t, _np(trial.torque_Nm), color="C0", label=name)
    ax_a.plot(t, _np(trial.angle_deg), color="C0", label=name)
    if simulated is not None:
        if simulated.n_samples != trial.n_samples:
            raise ValueError(f"trial {trial.name!r}: simulated has {simulated.n_samples} samples, recorded {trial.n_samples}")
        ax_m.plot(_np(simulated.t_s), _np(simulated.torque_Nm), "--", color="C1", label="simulated")
        if trial.protocol == "load":
            ax_a.plot(_np(simulated.t_s), _np(simulated.angle_deg), "--", color="C1", label="simulated")
        ax_m.legend(loc="best")
    ax_m.set_ylabel(_TORQUE)
    ax_a.set_ylabel(_ANGLE)
    ax_a.set_xlabel(_TIME)
    fig.align_ylabels([ax_s, ax_m, ax_a])
    fig.suptitle(f"{_plain(trial.name)} ({trial.protocol} trial)")
    return fig


@_styled
def plot_fit(experiment, params, trials: list[str] | None = None, max_columns: int = 3):
    """Recorded torque and the model's teacher-forced torque, with residuals, per trial.

    The model's torque is computed from each trial's *recorded* angle and
    stimulation, as in the imposed protocol (`simulate_imposed`; load trials
    too), which is what the identification fits (docs/model.md, "Two plants, and why").

    **Arguments:**
    - `experiment`: an [`Experiment`][diffmuscle.experiment.Experiment].
    - `params`: the fitted [`MuscleParams`][].
    - `trials`: names of the trials to draw (default all, in file order).
    - `max_columns`: trials per row of the grid.

    **Returns:** a `Figure`; per trial a torque panel (N·m; data solid, model
    dashed) above a residual panel (model - data, N·m), against time (s).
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
    fig = _figure(figsize=(3.3 * ncol + 0.4, 3.3 * nrow), layout="constrained")
    axes = fig.subplots(2 * nrow, ncol, squeeze=False, gridspec_kw={"height_ratios": [2.0, 1.0] * nrow})
    for i, trial in enumerate(chosen):
        r, c = divmod(i, ncol)
        ax_m, ax_r = axes[2 * r, c], axes[2 * r + 1, c]
        ax_m.sharex(ax_r)
        out = simulate_imposed(params, jnp.asarray(trial.angle_deg), trial.recruitment(params))
        t, data, model = _np(trial.t_s), _np(trial.torque_Nm), _np(out.torque_Nm)
        res = model - data
        rms = float(np.sqrt(np.nanmean(res**2)))
        ax_m.plot(t, data, color="C0", label="data")
        ax_m.plot(t, model, "--", color="C1", label="model (teacher-forced)")
        ax_m.set_title(f"{_plain(trial.name)}: rms residual {rms:.3g} N·m")
        ax_m.set_ylabel(_TORQUE)
        ax_m.tick_params(labelbottom=False)
        ax_r.plot(t, res, color="C3", lw=1.0, label="model − data")
        ax_r.axhline(0.0, color="k", lw=0.5)
        ax_r.set_ylabel("residual (N·m)")
        ax_r.set_xlabel(_TIME)
    axes[0, 0].legend(loc="best")
    for j in range(len(chosen), nrow * ncol):
        r, c = divmod(j, ncol)
        axes[2 * r, c].set_visible(False)
        axes[2 * r + 1, c].set_visible(False)
    return fig


@_styled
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
      from h1 (just after a fast shortening, s = 0) to 1 (long after it,
      s -> inf) with time constant tau: both ends are drawn, an arrow marks
      the recovery and a labelled vertical line the threshold.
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
    fig = _figure(figsize=(5.0, 4.6), layout="constrained")
    ax = fig.subplots()
    if v_pts.size:
        ax.plot(v_pts, fv_pts, ".", ms=3, alpha=0.5, color="0.4", label="estimates, eq. (18)")
    if two_line is not None:
        h1, h2, h3 = (float(x) for x in (two_line.h1, two_line.h2_s_per_deg, two_line.h3_s_per_deg))
        fv = np.where(v <= 0.0, 1.0, np.maximum(np.maximum(1.0 - h3 * v, h1 - h2 * v), 0.0))
        ax.plot(v, fv, color="C0", label="two-line")
    if dynamic is not None:
        h1, h2, thr, tau = (float(x) for x in (dynamic.h1, dynamic.h2_s_per_deg, dynamic.thr_deg_per_s, dynamic.tau_s))
        above = v > thr
        below = int((~above).sum())
        ax.plot(v[above], np.maximum(h1 - h2 * v[above], 0.0), color="C1", label=r"dynamic, $v > v_\mathrm{thr}$")
        ax.plot(
            v[~above], np.ones(below), "--", color="C1", label=r"dynamic, $v \leq v_\mathrm{thr}$, recovered ($s \to \infty$)"
        )
        ax.plot(
            v[~above],
            np.full(below, h1),
            ":",
            color="C1",
            label=r"dynamic, $v \leq v_\mathrm{thr}$, just after shortening ($s = 0$)",
        )
        ax.axvline(thr, color="0.3", lw=0.8, ls="-.", label=rf"threshold $v_\mathrm{{thr}}$ = {thr:.3g} deg/s")
        if below:
            # the recovery from h1 to 1 (s from 0 to inf), half-way between the axis's left end and thr
            va = 0.5 * (float(v[0]) + min(thr, float(v[-1])))
            ax.annotate("", xy=(va, 1.0), xytext=(va, h1), arrowprops={"arrowstyle": "->", "color": "C1", "lw": 0.9})
            ax.annotate(
                rf"recovery, $\tau$ = {tau:.3g} s",
                xy=(va, 0.5 * (1.0 + h1)),
                xytext=(4.0, 0.0),
                textcoords="offset points",
                color="C1",
                va="center",
                fontsize=7.5,
                bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.85},  # readable over the points
            )
    ax.set_xlabel("angular velocity $v$ (deg/s)")
    ax.set_ylabel("velocity factor $f_v$")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=2)
    ax.set_title("velocity–torque relation (Fig. 10)")
    return fig


@_styled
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

    **Returns:** a `Figure`: angle (deg) against maximal active torque (N·m),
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
    fig = _figure(figsize=(5.0, 3.5), layout="constrained")
    ax = fig.subplots()
    for i, (fa, label) in enumerate(zip(curves, labels, strict=True)):
        kx, ky = _np(fa.angle_deg), _np(fa.torque_Nm)
        ax.plot(ang, np.interp(ang, kx, ky), color=f"C{i}", label=_plain(label))
        ax.plot(kx, ky, "o", ms=3.5, color=f"C{i}", label="_knots")
    if curves:
        ax.plot([], [], "o", ms=3.5, color="0.4", label="knots")
    if points is not None:
        ax.plot(_np(points[0]), _np(points[1]), ".", ms=4, color="0.3", alpha=0.6, label="estimates, eqs. (16), (17)")
    ax.set_xlabel(_ANGLE)
    ax.set_ylabel(r"maximal active torque $f_\varphi(\varphi)$ (N·m)")
    ax.legend(loc="best")
    ax.set_title("angle–torque relation (Fig. 9d)")
    return fig


def _load_label(spec: dict) -> str:
    if "zeta" in spec:
        return rf"$C$ = {spec['C_deg_per_Nm']:g} deg/(N·m), $\zeta$ = {spec['zeta']:g}, $f_n$ = {spec['f_n_hz']:g} Hz"
    if "I_Nm_s2_per_deg" in spec:
        return (
            f"$I$ = {spec['I_Nm_s2_per_deg']:.3g} N·m·s²/deg, $B$ = {spec['B_Nm_s_per_deg']:.3g} N·m·s/deg, "
            f"$C$ = {spec['C_deg_per_Nm']:g} deg/(N·m)"
        )
    return ", ".join(f"{_plain(k)} = {v:.3g}" for k, v in spec.items() if k != "transform")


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


@_styled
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

    **Returns:** a `Figure` with the stimulation (µs), the angle (deg) and the
    torque (N·m) against time (s), one colour per load. Each load is one
    jitted scan; loads of the same kind compile once.
    """
    import jax.numpy as jnp

    from .experiment import load_from_spec
    from .plant import ContinuousPlant
    from .simulate import simulate_load

    if not loads:
        raise ValueError("plot_burst_responses: give at least one load")
    labels = [_load_label(s) for s in loads] if labels is None else [_plain(s) for s in labels]
    if len(labels) != len(loads):
        raise ValueError(f"{len(loads)} loads but {len(labels)} labels")
    t, pw = burst_input(params, pulse_width_us, rest_before_s, duration_s, rest_after_s)
    u = params.recruitment(jnp.asarray(pw))
    plant = ContinuousPlant(n_sub)
    fig = _figure(figsize=(6.0, 5.6), layout="constrained")
    ax_s, ax_a, ax_m = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [1.0, 2.0, 2.0]})
    ax_s.step(t, pw, where="post", color="k", lw=1.0)
    ax_s.set_ylabel(_PULSE)
    for i, (spec, label) in enumerate(zip(loads, labels, strict=True)):
        out = simulate_load(params, load_from_spec(spec), u, plant)
        ax_a.plot(t, _np(out.angle_deg), color=f"C{i}", label=label)
        ax_m.plot(t, _np(out.torque_Nm), color=f"C{i}", label=label)
    ax_a.set_ylabel(_ANGLE)
    ax_m.set_ylabel(_TORQUE)
    ax_m.set_xlabel(_TIME)
    fig.legend(*ax_a.get_legend_handles_labels(), loc="outside lower center", ncols=2 if len(loads) > 2 else 1)
    fig.align_ylabels([ax_s, ax_a, ax_m])
    fig.suptitle(rf"burst responses, continuous plant ($n_\mathrm{{sub}}$ = {n_sub}) (Fig. 7)")
    return fig


def delayed_reference(reference_deg, delay: int = 2) -> np.ndarray:
    """``r_{k-delay}`` with ``r_j = r_0`` for j < 0 (the reference the paper's
    controllers are scored against), shape `(N,)`."""
    r = _np(reference_deg)
    return np.concatenate([np.full(min(delay, r.size), r[0]), r[: max(r.size - delay, 0)]])


@_styled
def plot_controller_trial(result, T_sp_s: float = 0.1, title: str | None = None):
    """A closed-loop trial (Figs. 11-14): stimulation, torque, and the angle
    against the delayed reference ``r_{k-2}``.

    **Arguments:**
    - `result`: a [`ClosedLoopTrial`][diffmuscle.control.ClosedLoopTrial]
      (one trial: arrays of shape `(N,)`).
    - `T_sp_s`: the sample period (s), for the time axis.
    - `title`: the figure's title, plain text or mathtext (default none);
      the rms error is added.

    **Returns:** a `Figure` with three panels against time (s): u (-) with
    the pulse width (µs) on a second axis, torque (N·m), angle (deg) with
    ``r_{k-2}`` (and r_k, thin).
    """
    phi = _np(result.angle_deg)
    if phi.ndim != 1:
        raise ValueError(f"plot_controller_trial draws one trial; got angle_deg of shape {phi.shape} (index the batch first)")
    t = float(T_sp_s) * np.arange(phi.size)
    r = _np(result.reference_deg)
    fig = _figure(figsize=(6.0, 5.6), layout="constrained")
    ax_u, ax_m, ax_a = fig.subplots(3, 1, sharex=True)
    ax_u.step(t, _np(result.u), where="post", color="C0", label="recruitment $u_k$")
    ax_u.set_ylabel("recruitment $u$", color="C0")
    ax_u.set_ylim(-0.05, 1.05)
    ax_pw = ax_u.twinx()
    ax_pw.spines["right"].set_visible(True)
    ax_pw.grid(False)
    ax_pw.step(t, _np(result.pulse_width_us), where="post", color="C2", lw=0.9, alpha=0.8, label="pulse width")
    ax_pw.set_ylabel(_PULSE, color="C2")
    handles = ax_u.get_legend_handles_labels()[0] + ax_pw.get_legend_handles_labels()[0]
    ax_u.legend(handles=handles, loc="upper left", ncols=2)
    ax_m.plot(t, _np(result.torque_Nm), color="C0")
    ax_m.set_ylabel(_TORQUE)
    ax_a.plot(t, r, color="0.6", lw=0.8, label="reference $r_k$")
    ax_a.plot(t, delayed_reference(r, 2), "--", color="k", label="delayed reference $r_{k-2}$")
    ax_a.plot(t, phi, color="C3", label=r"angle $\varphi_k$")
    ax_a.set_ylabel(_ANGLE)
    ax_a.set_xlabel(_TIME)
    ax_a.legend(loc="best")
    fig.align_ylabels([ax_u, ax_m, ax_a])
    rms = f"rms error {float(np.asarray(result.rms_deg)):.3g} deg"
    fig.suptitle(f"{title}: {rms}" if title else rms)
    return fig
