"""`diffmuscle bench study`: a million closed-loop trials of 150 steps (the
paper's four controllers A-D x 250,000 plant/load draws) through the study
machinery, beside a vectorised NumPy closed loop on a subsample, both run
in one fresh child process, whose peak RSS (``ru_maxrss``) is the study's
own: its chunks are streamed to a temporary folder and summarised from
there, as `diffmuscle study` does.

A: compensator from a two_line model (built from the truth's h1, h2, h3),
B: compensator from the dynamic model, C: PID, D: B + PID; each built ONCE
on the model (the shipped `cat_soleus_default`) and the nominal load. The
plants are the truth with random errors (a, tau, h1, M_p0, C_p, f_angle
scale: Table I-B-like spreads) on randomly mis-known loads (C, f_n +-20 %).
float32 by default (the study's fast path; ``--float64`` to compare).

Figures (``--json``): trials, seconds (steady state, compiled), trials/s,
ns per trial-step, the warm-up (compile + one chunk per controller), the
NumPy baseline's trials/s on its subsample and the speed-up, the largest
|rms difference| between the two on the shared subsample, and the peak RSS
(MB) after the warm-up and at the end of the study (before the baseline).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

NOMINAL_LOAD = {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 85.0}
CPU_CHUNK_PER_DEVICE = 4096
GOALS_S = {"discrete": 2.5, "continuous": 15.0}  # seconds for GOAL_TRIALS trials
GOAL_TRIALS = 1_000_000  # the size the goals are set for: fewer trials leave the fixed costs unamortised
DRAWS_PER_SEED = 250_000
RSS_GOAL_MB = 1536.0  # 1e7 trials under 1.5 GB


def goal_verdict(plant: str, n_trials: int, seconds: float) -> tuple[bool | None, str]:
    """Whether `n_trials` trials in `seconds` meet the `plant`'s goal, and the
    words for it. The goal is set for a million trials; at fewer, the time per
    trial still carries each chunk's fixed cost, so it is not judged (None)."""
    goal = GOALS_S[plant]
    if n_trials < GOAL_TRIALS:
        return None, f"goal ({GOAL_TRIALS:.0e} trials in < {goal} s) not judged at {n_trials} trials"
    per_million = seconds * 1e6 / n_trials
    met = per_million < goal
    return met, f"goal {goal} s per million: {'met' if met else 'NOT met'} ({per_million:.2f} s)"


def add_arguments(p) -> None:
    p.add_argument("--plant", choices=["discrete", "continuous"], default="discrete", help="plant (default discrete)")
    p.add_argument("--n-sub", type=int, default=10, help="substeps of the continuous plant (default 10)")
    p.add_argument("--n-trials", type=int, default=1_000_000, help="total trials, split over the 4 controllers (default 1e6)")
    p.add_argument(
        "--numpy-trials", type=int, default=None, help="NumPy baseline subsample (default 20000 discrete, 2000 continuous)"
    )
    p.add_argument("--max-memory-mb", type=float, default=2048.0, help="chunk memory bound in MiB (default 2048)")
    p.add_argument("--chunk-size", type=int, default=None, help="trials per chunk (overrides --max-memory-mb)")
    p.add_argument("--float64", action="store_true", help="run in float64 instead of float32")
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        help="split the CPU into this many JAX devices (default: one per core; the batch is sharded over them)",
    )


def bench_config_dict(plant: str, n_sub: int, draws: int, float32: bool) -> dict:
    """The benchmark as a study config (see `diffmuscle.study`): `draws`
    plant/load draws per controller, over as many seeds of at most
    `DRAWS_PER_SEED` draws as that takes (a 1e7-trial study)."""
    n_seeds = -(-draws // DRAWS_PER_SEED)
    return {
        "model": "cat_soleus_default",
        "float32": float32,
        "seeds": list(range(n_seeds)),
        "draws": -(-draws // n_seeds),
        "loads": dict(NOMINAL_LOAD),
        "errors": {
            "a": {"uniform": [-0.2, 0.2]},
            "tau_s": {"uniform": [-0.1, 0.1]},
            "h1": {"uniform": [-0.05, 0.05]},
            "M_p0_Nm": {"uniform": [-0.2, 0.2]},
            "C_p_deg_per_Nm": {"uniform": [-0.3, 0.3]},
            "f_angle_scale": {"uniform": [-0.2, 0.2]},
            "load_C_deg_per_Nm": {"uniform": [-0.2, 0.2]},
            "load_f_n_hz": {"uniform": [-0.2, 0.2]},
        },
        "structure": {"plant": [plant], "n_sub": [n_sub]},
        "controllers": [
            {"name": "A", "kind": "compensator", "model_velocity": "two_line"},
            {"name": "B", "kind": "compensator", "model_velocity": "dynamic"},
            {"name": "C", "kind": "pid", "model_velocity": "dynamic"},
            {"name": "D", "kind": "combined", "model_velocity": "dynamic"},
        ],
        "references": ["paper"],
    }


# --------------------------------------------------------------------------- the NumPy baseline


def _impulse_invariant_np(I, B, C, T):
    """l1, l2, l3 of docs/model.md's impulse-invariant transform, from the poles
    (complex arithmetic; the critically damped limit where they coincide)."""
    disc = (B / (2 * I)) ** 2 - 1.0 / (I * C)
    root = np.sqrt(disc.astype(complex))
    p1, p2 = -B / (2 * I) + root, -B / (2 * I) - root
    e1, e2 = np.exp(p1 * T), np.exp(p2 * T)
    close = np.abs(p1 - p2) * T < 1e-6
    g = np.where(close, T * e1 / I, (e1 - e2) / (I * np.where(close, 1.0, p1 - p2)))
    return np.real(e1 + e2), np.real(-np.exp((p1 + p2) * T)), np.real(T * g)


def numpy_closed_loop(
    plant: dict,
    load: dict,
    ctrl: dict,
    reference: np.ndarray,
    noise: np.ndarray,
    *,
    kind: str = "continuous",
    n_sub: int = 10,
    T_sp: float = 0.1,
) -> np.ndarray:
    """A vectorised NumPy closed loop (over trials; a Python loop over time),
    written from docs/model.md independently of the JAX code: dynamic velocity
    factor, continuous (implicit Euler, exact piecewise solve) or discrete
    plant, and the controllers' one law.

    **Arguments** (arrays of shape `(B,)` unless said):
    - `plant`: ``a, h1, h2, tau, thr, M_p0, C_p``, ``fa_scale``, ``rc_shift``
      and the shared knots ``fa_ang, fa_tq, rc_pw, rc_u`` (1-D).
    - `load`: ``I, Bd, C, phi_nom`` (continuous natural parameters).
    - `ctrl`: ``c`` (B, N) feedforward (clipped), ``r_e`` (B, N) error
      reference, ``K, z1, z2``, ``feedback`` (bool), model knots ``rc_pw, rc_u``.
    - `reference`, `noise`: shape `(B, N)`.

    **Returns:** the rms error (deg), shape `(B,)`.
    """
    p, ld, c = plant, load, ctrl
    Bn, N = reference.shape
    a, h1, h2, tau, thr = p["a"], p["h1"], p["h2"], p["tau"], p["thr"]
    M_p0, C_p = p["M_p0"], p["C_p"]

    def f_angle(phi):
        return np.interp(phi, p["fa_ang"], p["fa_tq"]) * p["fa_scale"]

    def recovery(s):
        return 1.0 - (1.0 - h1) * np.exp(-s / tau)  # exp(-inf) = 0 at rest

    I, Bd, C, phi_nom = ld["I"], ld["Bd"], ld["C"], ld["phi_nom"]
    A1 = np.zeros(Bn)
    A2 = np.zeros(Bn)
    u_prev = np.zeros(Bn)
    w1 = np.zeros(Bn)
    e1 = np.zeros(Bn)
    e2 = np.zeros(Bn)
    sq = np.zeros(Bn)
    r_score = np.concatenate([reference[:, :1], reference[:, :1], reference[:, :-2]], axis=1)
    if kind == "continuous":
        phi = (phi_nom + C * M_p0) / (1.0 + C / C_p)
        v = np.zeros(Bn)
        s = np.full(Bn, np.inf)
        h = T_sp / n_sub
        alpha = I / h + Bd + h / C + h / C_p
    else:
        l1, l2, l3 = _impulse_invariant_np(I, Bd, C, T_sp)
        G = l3 / (1 - l1 - l2)
        phi1 = (phi_nom + G * M_p0) / (1.0 + G / C_p)
        phi2 = phi1.copy()
        M1 = M_p0 - phi1 / C_p
        s = np.full(Bn, np.inf)
    for k in range(N):
        if kind == "continuous":
            for _ in range(n_sub):
                beta = -I * v / h + (phi - phi_nom) / C - M_p0 + phi / C_p
                Kf = A1 * f_angle(phi)
                rec = recovery(s + h)
                r0 = (Kf * rec - beta) / alpha  # below threshold: fv = rec
                r1 = (Kf * h1 - beta) / (alpha + Kf * h2)  # above, fv = h1 - h2 v > 0
                r2 = -beta / alpha  # above, fv = 0
                ok0 = r0 <= thr
                ok1 = (alpha + Kf * h2 > 0) & (r1 > thr) & (h1 - h2 * r1 >= 0)
                ok2 = (r2 > thr) & (h1 - h2 * r2 <= 0)
                vn = np.minimum(np.minimum(np.where(ok0, r0, np.inf), np.where(ok1, r1, np.inf)), np.where(ok2, r2, np.inf))
                vn = np.where(ok0 | ok1 | ok2, vn, thr)
                s = np.where(vn > thr, 0.0, s + h)
                v = vn
                phi = phi + h * v
            A = 2 * a * A1 - a * a * A2 + (1 - a) ** 2 * u_prev
        else:
            phi = l1 * phi1 + l2 * phi2 + l3 * M1 + (1 - l1 - l2) * phi_nom
            A = 2 * a * A1 - a * a * A2 + (1 - a) ** 2 * u_prev
            vel = (phi - phi1) / T_sp
            above = vel > thr
            s = np.where(above, 0.0, s + T_sp)
            fv = np.where(above, np.maximum(h1 - h2 * vel, 0.0), recovery(s))
            M1 = A * f_angle(phi) * fv + M_p0 - phi / C_p
            phi2, phi1 = phi1, phi
        A2, A1 = A1, A
        if k >= 2:
            sq += (r_score[:, k] - phi) ** 2
        e = c["r_e"][:, k] - (phi + noise[:, k])
        raw = c["c"][:, k] + w1 + c["K"] * (e - (c["z1"] + c["z2"]) * e1 + c["z1"] * c["z2"] * e2)
        u = np.where(c["feedback"], np.clip(raw, 0.0, 1.0), np.clip(c["c"][:, k], 0.0, 1.0))
        w1, e2, e1 = u - c["c"][:, k], e1, e
        pw = np.interp(np.clip(u, 0.0, 1.0), c["rc_u"], c["rc_pw"])
        u_prev = np.interp(pw - p["rc_shift"], p["rc_pw"], p["rc_u"])
    return np.sqrt(sq / (N - 2))


def numpy_inputs(config, table, rows: np.ndarray, ctrl_rows: dict) -> tuple[dict, dict, dict, np.ndarray]:
    """The NumPy baseline's inputs for table `rows`: plant and load errors
    applied in NumPy from the config, and the controllers from `ctrl_rows`
    (one row per row of `rows`, from `built_controller_arrays`)."""
    m = config.model_dict
    cols = table.take(rows)
    n = rows.size

    def err(key):
        c = cols.get(f"err_{key}")
        return np.zeros(n) if c is None else c

    fv = m["f_velocity"]
    plant = {
        "a": m["a"] * (1 + err("a")),
        "h1": fv["h1"] * (1 + err("h1")),
        "h2": np.full(n, fv["h2_s_per_deg"]),
        "tau": fv["tau_s"] * (1 + err("tau_s")),
        "thr": np.full(n, fv["thr_deg_per_s"]),
        "M_p0": m["passive"]["M_p0_Nm"] * (1 + err("M_p0_Nm")),
        "C_p": m["passive"]["C_p_deg_per_Nm"] * (1 + err("C_p_deg_per_Nm")),
        "fa_scale": 1 + err("f_angle_scale"),
        "rc_shift": err("recruitment_shift_us"),
        "fa_ang": np.asarray(m["f_angle"]["angle_deg"], float),
        "fa_tq": np.asarray(m["f_angle"]["torque_Nm"], float),
        "rc_pw": np.asarray(m["recruitment"]["pulse_width_us"], float),
        "rc_u": np.asarray(m["recruitment"]["u"], float),
    }
    if "h2_s_per_deg" in config.errors:
        e = err("h2_s_per_deg")
        plant["h2"] = fv["h2_s_per_deg"] + e if config.errors["h2_s_per_deg"].absolute else fv["h2_s_per_deg"] * (1 + e)
    C = cols["C_deg_per_Nm"] * (1 + err("load_C_deg_per_Nm"))
    zeta = cols["zeta"] * (1 + err("load_zeta"))
    fn = cols["f_n_hz"] * (1 + err("load_f_n_hz"))
    w = 2 * np.pi * fn
    load = {"I": 1 / (C * w * w), "Bd": 2 * zeta / (C * w), "C": C, "phi_nom": cols["phi_nom_deg"] + err("load_phi_nom_deg")}
    kind = cols["controller_kind"]
    ref = ctrl_rows["reference"]
    u_ff = ctrl_rows["u_ff"]
    delayed = np.concatenate([ref[:, :1], ref[:, :1], ref[:, :-2]], axis=1)
    comb = (kind == "combined")[:, None]
    c = {
        "c": np.where((kind == "compensator")[:, None], u_ff, np.where(comb, np.clip(u_ff, 0, 1), 0.0)),
        "r_e": np.where(comb, delayed, ref),
        "K": ctrl_rows["K"],
        "z1": ctrl_rows["z1"],
        "z2": ctrl_rows["z2"],
        "feedback": kind != "compensator",
        "rc_pw": plant["rc_pw"],
        "rc_u": plant["rc_u"],
    }
    return plant, load, c, ref


def built_controller_arrays(config, table, plant_obj, dtype, rows: np.ndarray | None = None) -> dict:
    """The study's built controllers as NumPy arrays, one row per table row
    of `rows` (default all): ``reference`` and ``u_ff`` (n, N) (u_ff 0 for
    PID), ``K, z1, z2`` (n,) (0 for the compensator)."""
    from ..study import build_controllers, truth_params

    truth = truth_params(config, dtype)
    rows = np.arange(table.n_rows) if rows is None else np.asarray(rows)
    n = rows.size
    N = max(g.reference.N for g in table.groups)
    out = {"reference": np.zeros((n, N)), "u_ff": np.zeros((n, N)), "K": np.zeros(n), "z1": np.zeros(n), "z2": np.zeros(n)}
    for g in table.groups:
        sel = np.nonzero((rows >= g.start) & (rows < g.stop))[0]
        if sel.size == 0:
            continue
        gcols = table.take(rows[sel])
        ctrl, refs, _, of_row = build_controllers(truth, g, gcols, plant_obj, dtype)
        out["reference"][sel] = np.asarray(refs, float)[of_row]
        if hasattr(ctrl, "u_ff"):
            out["u_ff"][sel] = np.asarray(ctrl.u_ff, float)[of_row]
        if hasattr(ctrl, "gains"):
            for k in ("K", "z1", "z2"):
                out[k][sel] = np.broadcast_to(np.asarray(getattr(ctrl.gains, k), float), (of_row.max() + 1,))[of_row]
    return out


# --------------------------------------------------------------------------- the benchmark


def run(args) -> dict:
    """The benchmark in a fresh Python process (`_bench`), so that the peak
    RSS it reports is the study's own; returns its figures."""
    spec = {k: getattr(args, k) for k in ("plant", "n_sub", "n_trials", "numpy_trials", "max_memory_mb", "chunk_size")}
    import jax

    # the child compiles with the persistent cache where this command does (not with --no-cache)
    spec.update(
        float32=not args.float64,
        cpu_devices=args.cpu_devices,
        cache=bool(jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir),
    )
    with tempfile.TemporaryDirectory(prefix="diffmuscle-bench-study-") as tmp:
        (Path(tmp) / "spec.json").write_text(json.dumps(spec))
        subprocess.run([sys.executable, "-m", "diffmuscle.bench.study", tmp], check=True)
        figures = json.loads((Path(tmp) / "figures.json").read_text())
    print(
        f"bench study: {figures['trials']} trials in {figures['seconds']:.2f} s ({figures['trials_per_s']:,.0f} trials/s, "
        f"{figures['ns_per_trial_step']:.1f} ns per trial-step; warm-up {figures['warmup_seconds']:.1f} s); peak RSS "
        f"{figures['peak_rss_mb']:.0f} MB ({figures['rss_after_warmup_mb']:.0f} MB after the warm-up); numpy "
        f"{figures['numpy_trials_per_s']:,.0f} trials/s ({figures['numpy_ns_per_trial_step']:.0f} ns per trial-step): "
        f"x{figures['speedup_vs_numpy']:.1f}; {goal_verdict(figures['plant'], figures['trials'], figures['seconds'])[1]}; "
        f"max |rms jax - numpy| {figures['max_abs_rms_diff_deg']}",
        file=sys.stderr,
    )
    return figures


def _bench(folder: str) -> None:
    """The benchmark proper, in the child process of `run`: reads
    ``folder/spec.json``, streams the study's chunks to ``folder/out``,
    writes ``folder/figures.json``."""
    import jax

    from ..plant import ContinuousPlant, DiscretePlant
    from ..study import build_table, chunk_rows_for_memory, parse_config, run_study, summarise_blocks, use_cpu_devices

    folder = Path(folder)
    spec = json.loads((folder / "spec.json").read_text())
    if spec["cache"]:
        from ..cli import enable_compilation_cache

        enable_compilation_cache()
    use_cpu_devices(spec["cpu_devices"])
    float32 = spec["float32"]
    jax.config.update("jax_enable_x64", not float32)
    import jax.numpy as jnp

    dtype = jnp.float32 if float32 else jnp.float64
    plant_kind, n_sub = spec["plant"], spec["n_sub"]
    cfg_d = bench_config_dict(plant_kind, n_sub, max(1, spec["n_trials"] // 4), float32)
    config = parse_config(cfg_d, "<bench study>")
    table = build_table(config)
    n = table.n_rows
    N = config.references[0].N
    # small chunks stay in cache (measured fastest on CPU, see the report); the memory bound caps them
    chunk = spec["chunk_size"] or min(
        CPU_CHUNK_PER_DEVICE * jax.device_count(),
        chunk_rows_for_memory(N, n_sub, spec["max_memory_mb"], 4 if float32 else 8),
    )
    chunk = min(chunk, cfg_d["draws"])
    print(
        f"bench study: {n} trials x {N} steps, {plant_kind} plant, {'float32' if float32 else 'float64'}, "
        f"chunks of {chunk}, {jax.device_count()} device(s)",
        file=sys.stderr,
    )

    # warm-up: one chunk per controller compiles every closed loop with the main run's shapes
    warm_cfg = parse_config(dict(cfg_d, seeds=[0], draws=chunk), "<bench warm-up>")
    t0 = time.perf_counter()
    run_study(warm_cfg, build_table(warm_cfg), None, chunk_rows=chunk, progress=False)
    warm_s = time.perf_counter() - t0
    rss_warm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux

    t0 = time.perf_counter()
    res = run_study(config, table, folder / "out", chunk_rows=chunk, progress=True)
    run_s = time.perf_counter() - t0

    def blocks():
        for _, _, cols in res.blocks(("controller", "rms_deg")):
            yield (str(cols["controller"][0]),), cols["rms_deg"]

    t0 = time.perf_counter()
    summary = summarise_blocks(blocks)
    summary_s = time.perf_counter() - t0
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the study's peak, before the baseline

    # the NumPy baseline on a subsample of the same rows
    n_np = min(spec["numpy_trials"] or (20_000 if plant_kind == "discrete" else 2_000), n)
    rows = np.sort(np.random.default_rng(1).choice(n, n_np, replace=False))
    rms = np.empty(n_np)
    for a, b, cols in res.blocks(("rms_deg",)):
        m = (rows >= a) & (rows < b)
        rms[m] = cols["rms_deg"][rows[m] - a]
    plant_obj = ContinuousPlant(n_sub) if plant_kind == "continuous" else DiscretePlant()
    ctrl_rows = built_controller_arrays(config, table, plant_obj, dtype, rows)
    plant, load, ctrl, ref = numpy_inputs(config, table, rows, ctrl_rows)
    t0 = time.perf_counter()
    rms_np = numpy_closed_loop(plant, load, ctrl, ref, np.zeros_like(ref), kind=plant_kind, n_sub=n_sub)
    np_s = time.perf_counter() - t0

    steps = n * N
    both = np.isfinite(rms) & np.isfinite(rms_np)
    figures = {
        "plant": plant_kind,
        "n_sub": n_sub if plant_kind == "continuous" else None,
        "dtype": "float32" if float32 else "float64",
        "devices": jax.device_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),  # `study` asks for multi-output fusion (`_xla_flags`)
        "trials": n,
        "steps_per_trial": N,
        "chunk_trials": chunk,
        "seconds": run_s,
        "trials_per_s": n / run_s,
        "ns_per_trial_step": 1e9 * run_s / steps,
        "warmup_seconds": warm_s,
        "summary_seconds": summary_s,
        "peak_rss_mb": peak_rss,
        "rss_after_warmup_mb": rss_warm,
        "chunk_files_mb": sum(f.stat().st_size for f in (folder / "out" / "chunks").iterdir()) / 2**20,
        "numpy_trials": n_np,
        "numpy_seconds": np_s,
        "numpy_trials_per_s": n_np / np_s,
        "numpy_ns_per_trial_step": 1e9 * np_s / (n_np * N),
        "speedup_vs_numpy": (n / run_s) / (n_np / np_s),
        "numpy_seconds_for_all_trials": np_s * n / n_np,
        "max_abs_rms_diff_deg": float(np.max(np.abs(rms[both] - rms_np[both]))) if both.any() else None,
        "non_finite_trials": int(sum(e["n_diverged"] for e in summary)),
        "goal_seconds_per_million": GOALS_S[plant_kind],
        "seconds_per_million": run_s * 1e6 / n,
        "goal_met": goal_verdict(plant_kind, n, run_s)[0],
        "rss_goal_mb": RSS_GOAL_MB,
        "mean_rms_deg": {e["controller"]: e["mean_deg"] for e in summary},
    }
    (folder / "figures.json").write_text(json.dumps(figures))


if __name__ == "__main__":
    _bench(sys.argv[1])
