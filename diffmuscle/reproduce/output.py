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

__all__ = [
    "CSV_COLUMNS",
    "FIGURE_DPI",
    "FIGURE_NUMBERS",
    "FigureDrawing",
    "controller_figures",
    "format_table",
    "identification_figures",
    "make_figures",
    "results_csv",
    "results_json",
    "write_outputs",
]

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


FIGURE_DPI = 100  # of the PNGs `write_outputs` writes


def identification_figures(truth, config, identification) -> dict:
    """name -> matplotlib Figure of what the identification alone decides:
    Fig. 7 (burst responses of `truth` on `config`'s burst loads) and Fig. 10
    (the classical velocity-torque points with the fitted forms of
    `identification`, a `pipeline.Identification`)."""
    from .. import plots  # matplotlib: only when figures are made

    bursts = [
        {"C_deg_per_Nm": C, "zeta": z, "f_n_hz": f, "phi_nom_deg": phi_nom_for_rest(truth, C, config.rest_angle_deg)}
        for C, z, f in config.burst_loads
    ]
    figs = {"fig07_burst_responses": plots.plot_burst_responses(truth, bursts, n_sub=config.n_sub)}
    pts = identification.classical_dynamic.points
    figs["fig10_velocity_torque"] = plots.plot_velocity_torque(
        pts.velocity_deg_per_s,
        pts.fv,
        two_line=identification.two_line.params.f_velocity,
        dynamic=identification.dynamic.params.f_velocity,
    )
    return figs


def controller_figures(result) -> dict:
    """name -> matplotlib Figure: Figs. 11-14, one trial of each controller
    (the same load and plant)."""
    from .. import plots  # matplotlib: only when figures are made

    i = result.figure_trial
    g = result.grid
    where = (
        rf"$C$ = {g.C_deg_per_Nm[i]:g} deg/(N·m), $\zeta$ = {g.zeta[i]:g}, $f_n$ = {g.f_n_hz[i]:g} Hz, "
        f"perturbed plant {int(g.perturbation[i])}"
    )
    T = float(result.truth.T_sp_s)
    figs = {}
    for name in CONTROLLERS:
        title = f"Fig. {FIGURE_NUMBERS[name]}: {name}, {PAPER_TABLE_II[name]['label']}\n{where}"
        figs[f"fig{FIGURE_NUMBERS[name]}_controller_{name}"] = plots.plot_controller_trial(result.trial(name, i), T, title)
    return figs


def make_figures(result) -> dict:
    """name -> matplotlib Figure: Fig. 7 (burst responses of the truth),
    Fig. 10 (velocity-torque points with the fitted forms), Figs. 11-14
    (one trial of each controller, the same load and plant)."""
    return identification_figures(result.truth, result.config, result.identification) | controller_figures(result)


class FigureDrawing:
    """`write_outputs`' figures, drawn and encoded in one background thread
    while the run goes on: Figs. 7 and 10 as soon as the identification is
    known (`identified`, `run_reproduce`'s ``on_identification``), beside the
    controllers' building and closed loops, which mostly compile and leave
    a core free; Figs. 11-14 once `write_outputs` has the trials. The same
    bytes as drawn in the caller's thread.

    Every figure of a run is drawn in this one thread: matplotlib's style
    (`plots.STYLE`, an rc context) is process-wide state, so two threads
    drawing at once would mix their settings. A context manager: leaving it
    stops the thread (what is queued is dropped, a figure being drawn is
    finished). An error of a figure is raised by `encoded`, in the caller.

    ```python
    with FigureDrawing(("png",)) as drawing:
        result = run_reproduce(config, on_identification=drawing.identified)
        write_outputs(result, out, drawing=drawing)
    ```
    """

    def __init__(self, formats: tuple[str, ...] = ("png",), dpi: float = FIGURE_DPI):
        from concurrent.futures import ThreadPoolExecutor

        self.formats, self.dpi = tuple(formats), dpi
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="diffmuscle-figures")
        self._jobs = []

    def __enter__(self) -> FigureDrawing:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the thread: drop what is queued, wait for a figure being drawn."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def submit(self, make) -> None:
        """Draw ``make()`` (name -> Figure) and encode it, in the thread."""
        from .. import plots  # matplotlib: only when figures are made

        self._jobs.append(self._pool.submit(lambda: plots.encode_figures(make(), self.formats, self.dpi)))

    def identified(self, truth, config, identification) -> None:
        """Queue `identification_figures` (``on_identification``'s signature)."""
        self.submit(lambda: identification_figures(truth, config, identification))

    def encoded(self) -> dict[str, dict[str, bytes]]:
        """``{name: {format: bytes}}`` of every figure queued so far, in the
        order queued, once drawn; a figure's error is raised here."""
        encoded = {}
        for job in self._jobs:
            encoded |= job.result()
        return encoded


def write_outputs(
    result,
    out: str | Path,
    figures: bool = True,
    progress=None,
    formats: tuple[str, ...] = ("png",),
    started: float | None = None,
    drawing: FigureDrawing | None = None,
) -> Path:
    """Write everything into the folder `out` atomically, with the manifest
    of ``diffmuscle reproduce`` (a failure leaves no folder, or the previous
    one untouched); the figures in `formats` (`outputs.FIGURE_FORMATS`).
    `progress` reports the figures as a stage, its total counted from
    `started` (a `time.perf_counter` value: the run's start; default now).
    `drawing`: a `FigureDrawing` of these `formats` that has the
    identification's figures queued already; the rest are drawn in it too.
    An existing `out` is replaced: check it first with
    `diffmuscle.outputs.claim_output`. **Returns:** the folder."""
    if figures and drawing is not None and drawing.formats != tuple(formats):
        raise ValueError(f"the drawing encodes {drawing.formats}, the figures asked for are {tuple(formats)}")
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
            Stages(progress, t0=started).run("figures", _write_figures, result, tmp, formats, drawing)
    return out


def _write_figures(result, folder: Path, formats, drawing: FigureDrawing | None) -> list[Path]:
    from .. import plots  # matplotlib: only when figures are made

    if drawing is None:
        return plots.save_figures(make_figures(result), folder, formats, dpi=FIGURE_DPI)
    drawing.submit(lambda: controller_figures(result))
    return plots.write_encoded(drawing.encoded(), folder)
