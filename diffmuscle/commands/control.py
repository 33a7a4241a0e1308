"""`diffmuscle control`: one closed-loop trial (compensator, PID or both)."""

from __future__ import annotations

import json
import math
import sys

from ..outputs import add_force

_LOAD_KEYS = {"C": "C_deg_per_Nm", "zeta": "zeta", "f_n": "f_n_hz", "phi_nom": "phi_nom_deg"}


def register(sub) -> None:
    p = sub.add_parser(
        "control",
        help="run one closed-loop trial: the model-based compensator, the PID or both",
        description="Build a controller from --model and run it against --plant (default: the model itself). "
        "Prints JSON (rms_deg, the PID gains K, z1, z2, K_bracketed: whether the K tuning reached its overshoot "
        "target, null where K was not tuned; saturation counts) on stdout.",
    )
    p.add_argument(
        "--model", required=True, help="the controller's model: parameter JSON (format: docs/model.md), or a fit result"
    )
    p.add_argument("--plant", help="the plant's parameter JSON (default: the model)")
    p.add_argument("--plant-kind", choices=["continuous", "discrete"], default="continuous", help="plant (default continuous)")
    p.add_argument(
        "--n-sub", type=int, help="continuous plant substeps per stimulus period (default 10); only with --plant-kind continuous"
    )
    p.add_argument(
        "--load", required=True, help="C=..,zeta=..,f_n=..,phi_nom=.. (deg/(N*m), -, Hz, deg) [,transform=impulse|gain_matched]"
    )
    p.add_argument(
        "--controller",
        required=True,
        choices=["compensator", "pid", "combined"],
        help="compensator: the open-loop inverse of the model, eqs. (9)-(13); pid: the PID of eq. (14), K by the "
        "paper's 5 deg step rule; combined: both (the paper's Fig. 5)",
    )
    p.add_argument(
        "--velocity",
        choices=["two_line", "dynamic"],
        help="convert the model's velocity factor: dynamic -> two_line keeps h1, h2, h3 (h3 required); "
        "two_line -> dynamic keeps h1, h2, h3 and sets tau_s to diffmuscle.variants.TWO_LINE_TO_DYNAMIC_TAU_S "
        "(a typical Table I tau) and thr_deg_per_s = (1-h1)/(h3-h2), where the two lines meet",
    )
    p.add_argument(
        "--reference",
        help="reference CSV with columns t_s, angle_deg (format: docs/model.md, 'A reference'; default: the paper-like "
        "reference from the plant's rest)",
    )
    p.add_argument("--K", type=float, help="PID gain (u per deg) instead of the paper's tuning rule")
    p.add_argument("--overshoot", type=float, help="tuning target (default 0.20 pid, 0.10 combined)")
    p.add_argument(
        "--out",
        help="folder to write trial.csv and summary.json into, atomically: a new path, or this command's earlier "
        "output (see --force)",
    )
    add_force(p)
    p.set_defaults(run=run)


def parse_load(text: str):
    """``C=200,zeta=2,f_n=3,phi_nom=85[,transform=..]`` -> SecondOrderLoad."""
    from ..io import InputError, _Where, validate_load
    from ..load import SecondOrderLoad

    values, transform, seen = {}, "impulse", set()
    for part in filter(None, (s.strip() for s in text.split(","))):
        key, sep, val = part.partition("=")
        key = key.strip()
        if not sep:
            raise InputError(f"--load: {part!r} is not key=value")
        if key in seen:  # which value is meant cannot be told (JSON refuses a repeated key too)
            raise InputError(f"--load: {key} is given twice")
        seen.add(key)
        if key == "transform":
            if val not in ("impulse", "gain_matched"):
                raise InputError(f"--load: transform must be impulse or gain_matched, got {val!r}")
            transform = val
            continue
        if key not in _LOAD_KEYS:
            raise InputError(f"--load: unknown key {key!r}; expected {', '.join(_LOAD_KEYS)} (and optionally transform)")
        try:
            x = float(val)
        except ValueError:
            raise InputError(f"--load: {key}={val!r} is not a number") from None
        if not math.isfinite(x):
            raise InputError(f"--load: {key} must be finite, got {x}")
        values[key] = x
    missing = [k for k in _LOAD_KEYS if k not in values]
    if missing:
        raise InputError(f"--load: missing {', '.join(missing)}")
    for k in ("C", "zeta", "f_n"):
        if values[k] <= 0:
            raise InputError(f"--load: {k} must be > 0, got {values[k]}")
    # the limits an experiment file's load is read with (io module docstring)
    validate_load({_LOAD_KEYS[k]: v for k, v in values.items()}, _Where("--load"), "load")
    return SecondOrderLoad.from_natural(values["C"], values["zeta"], values["f_n"], values["phi_nom"], transform)


def convert_velocity(params, kind: str | None, source: str):
    """The model with its velocity factor converted to `kind` (see --velocity
    and `diffmuscle.variants.convert_velocity`); errors name `source`."""
    from ..errors import InputError
    from ..variants import convert_velocity as convert

    try:
        return convert(params, kind)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None


def read_reference(path: str, T_sp: float):
    """A CSV with columns t_s, angle_deg at t_s = k*T_sp (`io.read_reference_csv`)."""
    from ..io import read_reference_csv

    return read_reference_csv(path, T_sp)[0]


def run(args) -> int:
    import jax.numpy as jnp
    import numpy as np

    from ..control import PID, RUNAWAY_RMS_DEG, Combined, build_controller_with_tuning, closed_loop, paper_reference, ran_away
    from ..control.reference import RAMP_DEG, RAMP_DEG_PER_S
    from ..io import MAX_N_SUB, InputError, dumps_json, read_params
    from ..outputs import claim_output
    from ..plant import ContinuousPlant, DiscretePlant

    target = None
    if args.out is not None:
        target = claim_output(args.out, "control", args.force, inputs=[args.model, args.plant, args.reference])
    model = convert_velocity(read_params(args.model), args.velocity, args.model)
    plant_params = read_params(args.plant) if args.plant else model
    if abs(float(plant_params.T_sp_s) - float(model.T_sp_s)) > 1e-12:
        raise InputError(
            f"{args.plant}: T_sp_s = {float(plant_params.T_sp_s)} s disagrees with the model's {float(model.T_sp_s)} s"
        )
    load = parse_load(args.load)
    if args.n_sub is not None and args.plant_kind != "continuous":
        raise InputError("--n-sub applies to --plant-kind continuous only")
    n_sub = 10 if args.n_sub is None else args.n_sub
    if not 1 <= n_sub <= MAX_N_SUB:
        raise InputError(f"--n-sub must be from 1 to {MAX_N_SUB}, got {n_sub}")
    plant = ContinuousPlant(n_sub) if args.plant_kind == "continuous" else DiscretePlant()
    if args.controller == "compensator" and (args.K is not None or args.overshoot is not None):
        raise InputError("--K and --overshoot apply to the pid and combined controllers")
    if args.K is not None and not (math.isfinite(args.K) and args.K >= 0):
        raise InputError(f"--K must be a finite number >= 0, got {args.K}")
    if args.overshoot is not None and not (math.isfinite(args.overshoot) and args.overshoot > 0):
        raise InputError(f"--overshoot must be a finite fraction > 0, got {args.overshoot}")

    if args.reference:
        reference = jnp.asarray(read_reference(args.reference, float(model.T_sp_s)))
    else:
        rest = plant.rest_angle_deg(plant_params, plant.prepare(plant_params, load))
        if not math.isfinite(float(rest)):  # the reference starts there: say why it cannot, not that it is NaN
            raise InputError(
                f"--load {args.load}: the {args.plant_kind} plant has no finite rest angle with this load (its "
                "discretisation at the stimulus period overflows); a load this stiff or fast cannot be simulated"
            )
        reference = paper_reference(rest, model.T_sp_s)
        if float(jnp.max(reference) - jnp.min(reference)) == 0.0:  # sampled too coarsely: a score of nothing
            raise InputError(
                f"{args.model}: T_sp_s = {float(model.T_sp_s):g} s: the default reference (hold 1 s, ramp up "
                f"{RAMP_DEG:g} deg at {RAMP_DEG_PER_S:g} deg/s, hold 4 s, ramp back) sampled every "
                f"{float(model.T_sp_s):g} s never leaves the rest angle, so its rms would say nothing of the "
                "controller; give a --reference"
            )
    if args.controller != "compensator" and args.K is None:
        print("diffmuscle control: tuning K on the model's 5 deg step test", file=sys.stderr)
    built = build_controller_with_tuning(args.controller, model, load, reference, K=args.K, overshoot=args.overshoot)
    ctrl = built.controller
    if built.tuning is not None and bool(built.tuning.diverged):  # the warning above says why; no rms of an untuned K
        raise InputError(
            f"--model {args.model} with --load {args.load}: K tuning's step test diverged at every K, so the "
            f"{args.controller} controller has no gain; nothing reported (give --K to run it with a gain of your own)"
        )
    trial = closed_loop(ctrl, plant_params, load, reference, plant=plant)

    summary = {
        "controller": args.controller,
        "rms_deg": float(trial.rms_deg),
        "K": None,
        "K_bracketed": None if built.K_bracketed is None else bool(built.K_bracketed),
        "z1": None,
        "z2": None,
        "n_saturated_low": int(trial.n_saturated_low),
        "n_saturated_high": int(trial.n_saturated_high),
        "n_samples": int(reference.shape[0]),
        "plant_kind": plant.kind,
        "n_sub": n_sub if plant.kind == "continuous" else None,
    }
    if isinstance(ctrl, (PID, Combined)):
        summary.update(K=float(ctrl.gains.K), z1=float(ctrl.gains.z1), z2=float(ctrl.gains.z2))
    if ran_away(summary["rms_deg"]):
        raise InputError(
            f"the closed loop ran away (rms {summary['rms_deg']:.4g} deg: not finite, or beyond {RUNAWAY_RMS_DEG:g} deg); "
            "nothing written"
        )
    if target is not None:
        t = np.arange(reference.shape[0]) * float(model.T_sp_s)
        cols = {
            "t_s": t,
            "u": trial.u,
            "pulse_width_us": trial.pulse_width_us,
            "torque_Nm": trial.torque_Nm,
            "angle_deg": trial.angle_deg,
            "reference_deg": trial.reference_deg,
        }
        cols = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
        for k, c in cols.items():
            bad = np.flatnonzero(~np.isfinite(c))
            if bad.size:
                raise InputError(f"the closed loop produced a non-finite {k} at sample {int(bad[0])}; nothing written")
        lines = [",".join(cols)] + [",".join(repr(float(c[k])) for c in cols.values()) for k in range(t.size)]
        with target.folder() as tmp:
            (tmp / "trial.csv").write_text("\n".join(lines) + "\n")
            (tmp / "summary.json").write_text(dumps_json(summary) + "\n")
        print(f"diffmuscle control: wrote {args.out}/trial.csv", file=sys.stderr)
    print(json.dumps(summary, indent=2))
    return 0


__all__ = ["register", "run", "parse_load", "convert_velocity", "read_reference"]
