"""What `diffmuscle reproduce` writes: Table II as text, `results.json`,
`results.csv`, the parameter files and the paper's figures.

Writes, atomically, into the output folder (default ``runs/reproduce-<timestamp>/``):
- ``results.json``: ``{"controllers": {"A": {"rms_deg": [...], "mean_deg", "sd_deg", ...}, ...},
  "paper": {...Table II...}, "sign_tests": [...], "identified": {...}, "config": {...}, ...}``;
- ``results.csv``: one row per (controller, trial): the load, the
  perturbation index, the plant's rest angle, the excursion, a status
  (``ok``, or ``diverged`` where the closed loop ran away), the rms error;
  a cell is empty where its value is NaN or infinite (JSON: null);
- ``table.txt``: the printed Table II and sign tests;
- ``truth.json``, ``fit_dynamic.json``, ``fit_two_line.json``: parameter files;
- figures as PNG (and PDF/SVG with ``--format``): ``fig07_burst_responses.png``, ``fig10_velocity_torque.png``,
  ``fig11_controller_A.png`` .. ``fig14_controller_D.png``.
"""

from __future__ import annotations

import csv
import io as _io
import math
from pathlib import Path

from ..io import atomic_dir, dumps_json, params_to_dict, write_params
from ..stats import ALPHA
from .config import CONTROLLERS, PAPER_TABLE_II
from .pipeline import ReproduceResult, Stages, phi_nom_for_rest

__all__ = ["CSV_COLUMNS", "FIGURE_NUMBERS", "format_table", "results_json", "results_csv", "make_figures", "write_outputs"]

CSV_COLUMNS = (
    "controller",
    "trial",
    "perturbation",
    "C_deg_per_Nm",
    "zeta",
    "f_n_hz",
    "phi_nom_deg",
    "rest_angle_deg",
    "excursion_deg",
    "status",
    "rms_deg",
    "n_saturated_low",
    "n_saturated_high",
)
FIGURE_NUMBERS = {"A": 11, "B": 12, "C": 13, "D": 14}


def format_table(result: ReproduceResult) -> str:
    """Table II beside the paper's values, and the sign tests, as text."""
    lines = [
        "Table II (in silico)                    n    rms mean  s.d. (deg)   paper mean  s.d. (deg)",
    ]
    for name in CONTROLLERS:
        t, p = result.table[name], PAPER_TABLE_II[name]
        label = f"{name} {p['label']}"
        extra = f"  ({t['n_nonfinite']} non-finite left out)" if t["n_nonfinite"] else ""
        ours = f"{t['n']:4d}    {t['mean_deg']:6.2f}  {t['sd_deg']:5.2f}"
        lines.append(f"{label:<36s} {ours}        {p['mean_deg']:6.1f}  {p['sd_deg']:5.1f}{extra}")
    lines.append(f"ordering as in the paper (D lowest, A highest): {'yes' if result.ordering_holds() else 'no'}")
    lines.append(f"pairwise sign tests (two-sided exact binomial, alpha {ALPHA:g}); n+ = trials where the first is worse:")
    for t in result.sign_tests:
        verdict = "significant" if t.significant else "not significant"
        ties = f", {t.n_ties} ties" if t.n_ties else ""
        lines.append(f"  {t.a} vs {t.b}: n+ {t.n_plus:4d}, n- {t.n_minus:4d}{ties}, p = {t.p_value:.3g}  {verdict}")
    return "\n".join(lines)


def results_json(result: ReproduceResult) -> dict:
    """`results.json`'s content (module docstring); a NaN or infinite
    number (the mean of no finite trial, say) is null."""
    ctrl = {}
    for name in CONTROLLERS:
        t = result.table[name]
        ctrl[name] = {
            "label": PAPER_TABLE_II[name]["label"],
            "rms_deg": [float(x) if math.isfinite(x) else None for x in result.rms_deg[name]],
            "n": t["n"],
            "n_nonfinite": t["n_nonfinite"],
            "mean_deg": t["mean_deg"],
            "sd_deg": t["sd_deg"],
        }
    g = result.grid
    ident = result.identification

    def fit_info(res):
        return {"params": params_to_dict(res.params), "loss": res.loss, "converged": res.converged, "message": res.message}

    out = {
        "controllers": ctrl,
        "paper": {k: dict(v) for k, v in PAPER_TABLE_II.items()},
        "sign_tests": [t.as_dict() for t in result.sign_tests],
        "ordering_as_paper": result.ordering_holds(),
        "trials": {
            "C_deg_per_Nm": g.C_deg_per_Nm.tolist(),
            "zeta": g.zeta.tolist(),
            "f_n_hz": g.f_n_hz.tolist(),
            "phi_nom_deg": g.phi_nom_deg.tolist(),
            "perturbation": g.perturbation.tolist(),
            "rest_angle_deg": g.rest_angle_deg.tolist(),
            "excursion_deg": result.excursion_deg.tolist(),
        },
        "perturbations": {
            "z": {k: v.tolist() for k, v in g.z.items()},
            "plants": [params_to_dict(p) for p in g.plants],
        },
        "tuning": {k: v.tolist() for k, v in result.tuning.items()},
        "truth": params_to_dict(result.truth),
        "identified": {
            "classical_dynamic": params_to_dict(ident.classical_dynamic.params),
            "classical_two_line": params_to_dict(ident.classical_two_line.params),
            "gradient_dynamic": fit_info(ident.dynamic),
            "gradient_two_line": fit_info(ident.two_line),
        },
        "figure_trial": result.figure_trial,
        "config": result.config.as_dict(),
        "timings_s": dict(result.timings_s),
    }
    return _finite_or_none(out)


def _finite_or_none(x):
    """`x` (decoded JSON) with every NaN or infinite float replaced by None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    return x


def _num(x) -> str:
    """A CSV cell: the number, or empty where it is NaN or infinite."""
    x = float(x)
    return repr(x) if math.isfinite(x) else ""


def results_csv(result) -> str:
    """The CSV text: one row per controller and trial (see `CSV_COLUMNS`)."""
    g = result.grid
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for name in CONTROLLERS:
        tr = result.trials[name]
        for i in range(g.n_trials):
            w.writerow(
                [
                    name,
                    i,
                    int(g.perturbation[i]),
                    _num(g.C_deg_per_Nm[i]),
                    _num(g.zeta[i]),
                    _num(g.f_n_hz[i]),
                    _num(g.phi_nom_deg[i]),
                    _num(g.rest_angle_deg[i]),
                    _num(result.excursion_deg[i]),
                    "ok" if math.isfinite(float(result.rms_deg[name][i])) else "diverged",
                    _num(result.rms_deg[name][i]),
                    int(tr.n_saturated_low[i]),
                    int(tr.n_saturated_high[i]),
                ]
            )
    return buf.getvalue()


def make_figures(result) -> dict:
    """name -> matplotlib Figure: Fig. 7 (burst responses of the truth),
    Fig. 10 (velocity-torque points with the fitted forms), Figs. 11-14
    (one trial of each controller, the same load and plant)."""
    from .. import plots  # matplotlib: only when figures are made

    cfg = result.config
    ident = result.identification
    bursts = [
        {"C_deg_per_Nm": C, "zeta": z, "f_n_hz": f, "phi_nom_deg": phi_nom_for_rest(result.truth, C, cfg.rest_angle_deg)}
        for C, z, f in cfg.burst_loads
    ]
    figs = {"fig07_burst_responses": plots.plot_burst_responses(result.truth, bursts, n_sub=cfg.n_sub)}
    pts = ident.classical_dynamic.points
    figs["fig10_velocity_torque"] = plots.plot_velocity_torque(
        pts.velocity_deg_per_s, pts.fv, two_line=ident.two_line.params.f_velocity, dynamic=ident.dynamic.params.f_velocity
    )
    i = result.figure_trial
    g = result.grid
    where = (
        rf"$C$ = {g.C_deg_per_Nm[i]:g} deg/(N·m), $\zeta$ = {g.zeta[i]:g}, $f_n$ = {g.f_n_hz[i]:g} Hz, "
        f"perturbed plant {int(g.perturbation[i])}"
    )
    T = float(result.truth.T_sp_s)
    for name in CONTROLLERS:
        title = f"Fig. {FIGURE_NUMBERS[name]}: {name}, {PAPER_TABLE_II[name]['label']}\n{where}"
        figs[f"fig{FIGURE_NUMBERS[name]}_controller_{name}"] = plots.plot_controller_trial(result.trial(name, i), T, title)
    return figs


def write_outputs(
    result,
    out: str | Path,
    figures: bool = True,
    progress=None,
    formats: tuple[str, ...] = ("png",),
    started: float | None = None,
) -> Path:
    """Write everything into the folder `out` atomically, with the manifest
    of ``diffmuscle reproduce`` (a failure leaves no folder, or the previous
    one untouched); the figures in `formats` (`outputs.FIGURE_FORMATS`).
    `progress` reports the figures as a stage, its total counted from
    `started` (a `time.perf_counter` value: the run's start; default now).
    An existing `out` is replaced: check it first with
    `diffmuscle.outputs.claim_output`. **Returns:** the folder."""
    from .. import plots  # matplotlib: only when figures are made

    out = Path(out)
    with atomic_dir(out, command="reproduce") as tmp:
        (tmp / "results.json").write_text(dumps_json(results_json(result)) + "\n")
        (tmp / "results.csv").write_text(results_csv(result))
        (tmp / "table.txt").write_text(format_table(result) + "\n")
        write_params(tmp / "truth.json", result.truth)
        write_params(
            tmp / "fit_dynamic.json", result.identification.dynamic.params, fit=result.identification.dynamic.fit_block()
        )
        write_params(
            tmp / "fit_two_line.json", result.identification.two_line.params, fit=result.identification.two_line.fit_block()
        )
        if figures:
            Stages(progress, t0=started).run("figures", lambda: plots.save_figures(make_figures(result), tmp, formats, dpi=100))
    return out
