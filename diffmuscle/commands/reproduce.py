"""`diffmuscle reproduce`: the paper re-run in silico (see `diffmuscle.reproduce`).

Writes, atomically, into the output folder (default ``runs/reproduce-<timestamp>/``):
- ``results.json``: ``{"controllers": {"A": {"rms_deg": [...], "mean_deg", "sd_deg", ...}, ...},
  "paper": {...Table II...}, "sign_tests": [...], "identified": {...}, "config": {...}, ...}``;
- ``results.csv``: one row per (controller, trial): the load, the
  perturbation index, the plant's rest angle, the excursion, a status
  (``ok``, or ``diverged`` where the closed loop ran away), the rms error;
  a cell is empty where its value is NaN or infinite (JSON: null);
- ``table.txt``: the printed Table II and sign tests;
- ``truth.json``, ``fit_dynamic.json``, ``fit_two_line.json``: parameter files;
- figures as PNG (and PDF/SVG with ``--format``): ``fig07_burst_responses.png``,
  ``fig10_velocity_torque.png``, ``fig11_controller_A.png`` .. ``fig14_controller_D.png``.
"""

from __future__ import annotations

import csv
import io as _io
import math
import sys
import time
from pathlib import Path

from ..outputs import add_force, add_format_argument, figure_formats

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


def register(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        help="re-run the paper in silico: identification, controllers A-D, Table II (no arguments needed)",
        description="From the shipped cat-soleus-like truth: synthesise the identification experiment with noise, "
        "identify a dynamic and a two_line model (classical, then gradient), build the paper's controllers "
        "A (two_line compensator), B (dynamic compensator), C (PID), D (B + PID), run the ramp-hold-ramp trials on "
        "the Table I-A loads against plants perturbed within Table I-B's spreads (continuous plant, 100 Hz), "
        "print Table II beside the paper's with the pairwise sign tests, and write results and figures.",
    )
    p.add_argument("--quick", action="store_true", help="a smaller run (8 loads x 3 plants; under 30 s)")
    p.add_argument(
        "--out",
        help="output folder (default runs/reproduce-<timestamp>/), written atomically: a new path, or this "
        "command's earlier output (see --force)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and the perturbations (default 0)")
    p.add_argument(
        "--model-transform",
        choices=["gain_matched", "impulse"],
        help="how the controllers' model discretises the load (default gain_matched; impulse is the paper's "
        "impulse-invariant transform, whose static gain is 0.6-0.97 C)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    add_format_argument(p)
    add_force(p)
    p.set_defaults(run=run)


def _num(x) -> str:
    """A CSV cell: the number, or empty where it is NaN or infinite."""
    x = float(x)
    return repr(x) if math.isfinite(x) else ""


def results_csv(result) -> str:
    """The CSV text: one row per controller and trial (see `CSV_COLUMNS`)."""
    from ..reproduce import CONTROLLERS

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
    from .. import plots
    from ..reproduce import CONTROLLERS, PAPER_TABLE_II, _phi_nom_for_rest

    cfg = result.config
    ident = result.identification
    bursts = [
        {"C_deg_per_Nm": C, "zeta": z, "f_n_hz": f, "phi_nom_deg": _phi_nom_for_rest(result.truth, C, cfg.rest_angle_deg)}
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


def write_outputs(result, out: str | Path, figures: bool = True, progress=None, formats: tuple[str, ...] = ("png",)) -> Path:
    """Write everything into the folder `out` atomically, with the manifest
    of ``diffmuscle reproduce`` (a failure leaves no folder, or the previous
    one untouched); the figures in `formats` (`outputs.FIGURE_FORMATS`).
    An existing `out` is replaced: check it first with
    `diffmuscle.outputs.claim_output`. **Returns:** the folder."""
    from .. import plots
    from ..io import atomic_dir, dumps_json, write_params
    from ..reproduce import format_table

    say = progress or (lambda msg: None)
    out = Path(out)
    with atomic_dir(out, command="reproduce") as tmp:
        (tmp / "results.json").write_text(dumps_json(result.to_json()) + "\n")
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
            t = time.perf_counter()
            plots.save_figures(make_figures(result), tmp, formats, dpi=100)
            say(f"figures: {time.perf_counter() - t:.1f} s")
    return out


def run(args) -> int:
    from ..outputs import InputError, claim_output
    from ..reproduce import ReproduceConfig, format_table, run_reproduce

    if args.seed < 0:  # numpy's own message named no option
        raise InputError(f"--seed must be an integer >= 0, got {args.seed}")
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"reproduce: {msg}", file=sys.stderr, flush=True)

    changes = {}
    if args.model_transform:
        changes["model_transform"] = args.model_transform
    cfg = ReproduceConfig.quick_config(args.seed, **changes) if args.quick else ReproduceConfig.full(args.seed, **changes)
    out = Path(args.out) if args.out else Path("runs") / f"reproduce-{time.strftime('%Y%m%d-%H%M%S')}"
    target = claim_output(out, "reproduce", args.force)
    say(f"{'quick' if args.quick else 'full'} run, seed {args.seed}, output {out}")
    result = run_reproduce(cfg, progress=say)
    print(format_table(result))
    write_outputs(result, target.path, figures=not args.no_figures, progress=say, formats=figure_formats(args.formats))
    say(
        f"wrote {out}/ (results.json, results.csv, table.txt, parameter files{', figures' if not args.no_figures else ''}) "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0


__all__ = ["register", "run", "write_outputs", "results_csv", "make_figures", "CSV_COLUMNS"]
