"""`diffmuscle import`: a raw rig recording folder into an experiment folder
(layout and sampling: `diffmuscle.recording`)."""

from __future__ import annotations

import math
import sys

from ..outputs import add_force


def register(sub) -> None:
    p = sub.add_parser(
        "import",
        help="turn a raw rig recording (high-rate angle and torque, logged pulses) into an experiment folder",
        description=(
            "Read RAW/recording.json and its trial CSVs (time_s, angle_deg, torque_Nm, and a pulse_width_us column or "
            "a pulse-event file), check them (NaN, time order, gaps, pulse period, jittered and missing pulses, "
            "saturated sensors, trials without stimulation), sample angle and torque at every pulse by a local "
            "quadratic fit, and write an experiment folder at the stimulus period, with the imported angles' noise "
            "as angle_noise_deg for diffmuscle fit. Layout: the README's 'Raw recordings' and diffmuscle.recording."
        ),
    )
    p.add_argument("raw", metavar="RAW", help="raw recording folder with recording.json")
    p.add_argument(
        "--out",
        required=True,
        help="output experiment folder, written atomically: a new path, or this command's earlier output (see --force)",
    )
    p.add_argument(
        "--window-ms", type=float, help="half-width of the local fit around each pulse, ms (default T_sp/10: 10 ms at 0.1 s)"
    )
    p.add_argument(
        "--tolerance-ms",
        type=float,
        help="how far a pulse may be off the stimulus period, ms (default T_sp/50: 2 ms at 0.1 s)",
    )
    p.add_argument("--quiet", action="store_true", help="no summary on stderr")
    add_force(p)
    p.set_defaults(run=run)


def _ms(value: float | None, option: str) -> float | None:
    from ..io import InputError

    if value is None:
        return None
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{option} must be a finite number > 0, got {value}")
    return value / 1e3


def run(args) -> int:
    from ..io import InputError, read_recording, write_experiment
    from ..outputs import claim_output
    from ..recording import import_recording

    window_s, tolerance_s = _ms(args.window_ms, "--window-ms"), _ms(args.tolerance_ms, "--tolerance-ms")
    target = claim_output(args.out, "import", args.force, inputs=[args.raw])
    T_sp_s, raws = read_recording(args.raw)
    for value, option in ((window_s, "--window-ms"), (tolerance_s, "--tolerance-ms")):
        if value is not None and value >= T_sp_s / 2:
            raise InputError(f"{option} must be below half the stimulus period ({T_sp_s * 500:g} ms), got {value * 1e3:g}")
    try:
        experiment, reports = import_recording(raws, T_sp_s, half_window_s=window_s, tolerance_s=tolerance_s)
    except InputError as e:
        raise InputError(f"{args.raw}: {e}") from None
    write_experiment(target.path, experiment, command="import")
    if not args.quiet:
        for r in reports:
            if r.method == "fit":
                how = (
                    f"local quadratic over +-{r.half_window_s * 1e3:.3g} ms ({r.samples_per_window} samples at "
                    f"{r.rate_hz:.6g} Hz, -3 dB at {r.cutoff_hz:.3g} Hz); angle noise {r.angle_noise_raw_deg:.3g} deg "
                    f"per raw sample, {r.angle_noise_deg:.3g} deg per imported sample"
                )
            else:
                how = f"interpolated ({r.rate_hz:.6g} Hz is too low for a local fit)"
            print(f"import: trial {r.name!r}: {r.n_samples} samples; {how}", file=sys.stderr)
        noise = "" if experiment.angle_noise_deg is None else f", angle_noise_deg {experiment.angle_noise_deg:.3g}"
        print(f"wrote {len(experiment.trials)} trials to {args.out}{noise}", file=sys.stderr)
    return 0
