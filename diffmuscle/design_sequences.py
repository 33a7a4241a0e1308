"""Designed trials beyond the candidate grid: imposed sequences shaped by gradient.

The relaxed design of [`design`][diffmuscle.design] is the global optimum
over its candidate library, and only over it. The equivalence theorem of
approximate design (Kiefer and Wolfowitz; for any concave, differentiable
criterion ``Phi`` of ``I(w) = sum_c w_c I_c``) says more: under a sample
budget, a design is optimal over a larger set of trials if and only if no
trial ``x`` of that set has a larger gain per sample,

``g(x) = dPhi(I; I_x) / n_x``  (the directional derivative along ``x``'s
information, per sample),

than ``kappa``, the value its own trials share (the budget's Lagrange
multiplier). `gain_per_sample` computes ``g`` for a stack of trials.

So the library can be grown where it is not optimal (a vertex-direction
method with column generation, `grow_library`):

1. At the relaxed optimum, the imposed candidates with the largest gain per
   sample become seeds.
2. Each seed becomes a free imposed sequence (`refine_sequences`): its angle
   and pulse width at every sample are free within the rig's limits (angles
   in range, at most the fastest ramp's speed per sample, pulse widths in
   range; samples without stimulation in the seed stay without, so the
   length and the on/off timing are the seed's), and ``g`` is maximised by
   Adam on unconstrained coordinates that keep every limit exactly.
3. Sequences whose gain beats ``kappa`` by more than a tolerance join the
   library (as [`protocols.imposed_sequence`][diffmuscle.protocols.imposed_sequence]
   trials), the relaxation restarts warm, and 1-3 repeat until no sequence
   does.

The last round's best ``g / kappa`` is reported: close to 1 says that no
seed's neighbourhood improves the design, a local certificate (the
search over sequences is not concave). Load trials are not shaped: a
load trial's teacher-forced information depends only on its recorded angles
and pulse widths, which an imposed sequence can play wherever the load
trial stays within the rig's angle range and speed limit.

Cost: one batched ascent (all seeds padded to one length, one compilation)
and one relaxation per round.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import design, protocols
from .identify.data import FitData
from .params import MuscleParams

__all__ = ["gain_per_sample", "refine_sequences", "grow_library", "SEED_KINDS"]

# Candidates whose inputs an imposed sequence reproduces exactly (their angles are set by a motor).
SEED_KINDS = ("isometric_train", "isokinetic_ramp", "passive_sinusoid", "imposed_sequence")
_TANH_EDGE = 0.999  # seeds at the speed limit start just inside it (atanh(1) is infinite)


@eqx.filter_jit
def _gains(info_design, infos, n_samples, scales, kind, sharpness):
    # infos (G, C, p, p): the jvp of the criterion along each candidate, per sample
    def phi(I):
        return design.criterion(I, scales, kind, sharpness)

    def one(Ic):
        return jax.jvp(phi, (info_design,), (Ic,))[1]

    return jax.vmap(one, in_axes=1)(infos) / n_samples


def gain_per_sample(
    info_design: np.ndarray,
    infos: np.ndarray,
    n_samples: np.ndarray,
    scales: np.ndarray,
    kind: str = "D",
    sharpness: float = 100.0,
) -> np.ndarray:
    """The criterion's gain per sample of adding each trial to a design.

    **Arguments:** `info_design` `(G, p, p)` the design's information per
    guess; `infos` `(G, C, p, p)` the candidates'; `n_samples` `(C,)`;
    `scales` `(G, p)` and `kind` as [`design.criterion`][diffmuscle.design.criterion];
    `sharpness` R's smooth maximum (the relaxation's last, 100).

    **Returns:** `(C,)`: ``dPhi(I; I_c) / n_c``, the derivative of the
    criterion along candidate c's information, per sample (criterion units
    per sample). At a relaxed optimum the candidates in the design share the
    largest value (the equivalence theorem).
    """
    return np.asarray(
        _gains(
            jnp.asarray(info_design),
            jnp.asarray(infos),
            jnp.asarray(n_samples, float),
            jnp.asarray(scales),
            kind,
            jnp.asarray(float(sharpness)),
        )  # fmt: skip
    )


def _stack(guesses: Sequence[MuscleParams]) -> MuscleParams:
    params = [jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if eqx.is_array(x) else x, g) for g in guesses]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)


class _Box(eqx.Module):
    """The rig's limits for a sequence (static shapes, traced values)."""

    pw_lo: jax.Array
    pw_hi: jax.Array
    ang_lo: jax.Array
    ang_hi: jax.Array
    step_deg: jax.Array  # the most the angle may move in one sample


def _inputs(z, on, valid, box: _Box):
    """Pulse widths and angles `(S, N)` from unconstrained `z` `(2, S, N)`:
    pulse widths in range where `on` (else 0); the first angle in range and
    each next one within `step_deg` of it, clipped to the range (exact, so a
    sequence never leaves the rig's limits). Padded samples repeat the last."""
    pw = on * (box.pw_lo + (box.pw_hi - box.pw_lo) * jax.nn.sigmoid(z[0]))
    first = box.ang_lo + (box.ang_hi - box.ang_lo) * jax.nn.sigmoid(z[1][:, 0])
    # just inside the speed limit, so that settings rounded to 1e-6 deg keep it too
    steps = box.step_deg * (1.0 - 1e-6) * jnp.tanh(z[1][:, 1:]) * valid[:, 1:]

    def body(prev, d):
        nxt = jnp.clip(prev + d, box.ang_lo, box.ang_hi)
        return nxt, nxt

    _, rest = jax.lax.scan(body, first, steps.T)
    return pw, jnp.concatenate([first[:, None], rest.T], axis=1)


def _start(pw, ang, on, box: _Box):
    """`z` that reproduces seed inputs `(S, N)` (to the edge of the tanh)."""
    span = box.pw_hi - box.pw_lo
    p = jnp.clip((pw - box.pw_lo) / jnp.where(span > 0, span, 1.0), 1e-4, 1 - 1e-4)
    z0 = jnp.where(on > 0, jnp.log(p / (1 - p)), 0.0)
    a_span = box.ang_hi - box.ang_lo
    q = jnp.clip((ang[:, 0] - box.ang_lo) / jnp.where(a_span > 0, a_span, 1.0), 1e-4, 1 - 1e-4)
    d = jnp.clip(jnp.diff(ang, axis=1) / box.step_deg, -_TANH_EDGE, _TANH_EDGE)
    z1 = jnp.concatenate([jnp.log(q / (1 - q))[:, None], jnp.arctanh(d)], axis=1)
    return jnp.stack([z0, z1])


def _information(stacked, pw, ang, valid, free, sigmas):
    # (G, S, p, p): every guess's information of every sequence (design's own Jacobian)
    S, N = pw.shape
    data = FitData(ang, jnp.zeros((S, N)), pw, jnp.ones((S,), bool), valid, jnp.asarray(1.0))
    return jax.vmap(lambda prm, sig: design._information(prm, data, free, sig))(stacked, sigmas)


@eqx.filter_jit
def _ascend(z0, on, valid, n, box, stacked, sigmas, info_design, scales, kind, sharpness, kappa, free, steps, lr):
    def phi(I):
        return design.criterion(I, scales, kind, sharpness)

    def gains(z):
        pw, ang = _inputs(z, on, valid, box)
        Ix = _information(stacked, pw, ang, valid, free, sigmas)
        return jax.vmap(lambda I_s: jax.jvp(phi, (info_design,), (I_s,))[1], in_axes=1)(Ix) / n

    opt = optax.adam(lr)

    def body(carry, _):
        z, state, best_z, best_g = carry
        g, pull = jax.vjp(gains, z)
        # each seed keeps its best iterate (Adam's path need not rise monotonically)
        better = g > best_g
        best_z = jnp.where(better[None, :, None], z, best_z)
        best_g = jnp.where(better, g, best_g)
        (grad,) = pull(-jnp.ones_like(g) / kappa)
        upd, state = opt.update(grad, state, z)
        return (optax.apply_updates(z, upd), state, best_z, best_g), None

    init = (z0, opt.init(z0), z0, jnp.full(z0.shape[1], -jnp.inf))
    (z, _, best_z, best_g), _ = jax.lax.scan(body, init, None, length=steps)
    last = gains(z)
    return _inputs(jnp.where((last > best_g)[None, :, None], z, best_z), on, valid, box)


def refine_sequences(
    guesses: Sequence[MuscleParams],
    seeds: Sequence[tuple[np.ndarray, np.ndarray]],
    info_design: np.ndarray,
    scales: np.ndarray,
    sigmas: Sequence[float],
    limits: design.RigLimits,
    *,
    free: Sequence[str] = design.DESIGN_NAMES,
    kind: str = "D",
    sharpness: float = 100.0,
    kappa: float = 1.0,
    steps: int = 600,
    lr: float = 0.05,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Shape each seed trial's inputs to maximise its gain per sample.

    **Arguments:**
    - `guesses`: the design's guesses (the same knot counts).
    - `seeds`: ``(pulse_width_us, angle_deg)`` per seed, each `(n,)`; a
      sample with pulse width 0 stays unstimulated.
    - `info_design` `(G, p, p)`, `scales` `(G, p)`, `kind`, `sharpness`: the
      design and its criterion (`gain_per_sample`); `sigmas` the torque
      noise sd per guess (N*m); `kappa` the design's own gain per sample (the
      objective's unit, so that one learning rate serves every criterion).
    - `limits`: the rig ([`design.RigLimits`][diffmuscle.design.RigLimits]):
      pulse widths and angles in their ranges, the angle moving at most
      ``ramp_speed_deg_per_s[1] * T_sp`` per sample.
    - `steps`, `lr`: Adam steps and rate on the unconstrained coordinates.

    **Returns:** ``(pulse_width_us, angle_deg)`` per seed, within the limits:
    the best iterate of each seed's ascent, so never below the seed as
    parametrised (all seeds run as one batch, padded to the longest, one
    compilation).
    """
    if not seeds:
        return []
    free = design._check_free(free)
    lengths = [int(np.asarray(pw).size) for pw, _ in seeds]
    N = max(lengths)
    S = len(seeds)
    pw0, ang0, valid = np.zeros((S, N)), np.zeros((S, N)), np.zeros((S, N))
    for i, (pw, ang) in enumerate(seeds):
        k = lengths[i]
        pw0[i, :k], pw0[i, k:] = pw, 0.0
        ang0[i, :k], ang0[i, k:] = ang, np.asarray(ang)[-1]
        valid[i, :k] = 1.0
    on = (pw0 > 0).astype(float)
    pw_lo, pw_hi = (float(x) for x in limits.pulse_width_us)
    a_lo, a_hi = (float(x) for x in limits.angle_deg)
    T = float(guesses[0].T_sp_s)
    box = _Box(*(jnp.asarray(x) for x in (pw_lo, pw_hi, a_lo, a_hi, float(limits.ramp_speed_deg_per_s[1]) * T)))
    pw0 = np.where(on > 0, np.clip(pw0, pw_lo, pw_hi), 0.0)
    ang0 = np.clip(ang0, a_lo, a_hi)
    z0 = _start(jnp.asarray(pw0), jnp.asarray(ang0), jnp.asarray(on), box)
    pw, ang = _ascend(
        z0, jnp.asarray(on), jnp.asarray(valid), jnp.asarray(lengths, float), box, _stack(guesses),
        jnp.asarray(np.asarray(sigmas, float)), jnp.asarray(info_design), jnp.asarray(scales), kind,
        jnp.asarray(float(sharpness)), jnp.asarray(float(kappa)), free, int(steps), jnp.asarray(float(lr)),
    )  # fmt: skip
    pw, ang = np.asarray(pw), np.asarray(ang)
    return [(pw[i, : lengths[i]].copy(), ang[i, : lengths[i]].copy()) for i in range(S)]


def _seed_inputs(spec: design.TrialSpec, trial) -> tuple[np.ndarray, np.ndarray] | None:
    if spec.kind not in SEED_KINDS or trial is None:
        return None
    return np.asarray(trial.pulse_width_us, float), np.asarray(trial.angle_deg, float)


def _sequence_infos(guesses, sequences, free, sigmas) -> np.ndarray:
    """`(G, S, p, p)`: each guess's information of ``(pulse_width_us, angle_deg)`` sequences."""
    return np.stack(
        [
            design.trial_information(
                guess,
                [protocols.imposed_sequence(guess, ang, pw, name=f"seq_{j}") for j, (pw, ang) in enumerate(sequences)],
                free,
                sigma,
            )  # fmt: skip
            for guess, sigma in zip(guesses, sigmas, strict=True)
        ]
    )


def grow_library(
    guesses: Sequence[MuscleParams],
    specs: list[design.TrialSpec],
    seed_trials: Sequence,
    infos: np.ndarray,
    n_samples: np.ndarray,
    w: np.ndarray,
    scales: np.ndarray,
    sigmas: Sequence[float],
    limits: design.RigLimits,
    budget_samples: float,
    *,
    free: Sequence[str] = design.DESIGN_NAMES,
    kind: str = "D",
    rounds: int = 3,
    seeds_per_round: int = 8,
    tol: float = 0.01,
    steps: int = 1500,
    ascent_steps: int = 600,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[design.TrialSpec], np.ndarray, np.ndarray, np.ndarray, dict]:
    """Grow the candidate library by shaped sequences until the relaxed
    design is optimal against them (module docstring).

    **Arguments:** `specs` `(C)` and `seed_trials` (each candidate simulated
    under the first guess, or None) the library; `infos` `(G, C, p, p)`,
    `n_samples` `(C,)`, `w` `(C,)` its relaxed design; `scales`, `sigmas`,
    `limits`, `budget_samples`, `free`, `kind` as `design.design_protocol`;
    `rounds` at most; the best `seeds_per_round` seed candidates by gain per
    sample; a sequence joins if its gain exceeds ``(1 + tol)*kappa``;
    `steps` the relaxation's, `ascent_steps` the sequences'.

    **Returns:** ``(specs, infos, n_samples, w, report)``: the grown library
    and its relaxed design; `report` has ``rounds`` (run), ``added``
    (sequences), ``gain_ratio`` (the last round's best sequence gain over
    kappa: at most ``1 + tol`` when the growth stopped because nothing
    improves) and ``converged`` (that stop, rather than the round limit).
    """
    say = progress or (lambda msg: None)
    specs = list(specs)
    seeds_all = [_seed_inputs(s, t) for s, t in zip(specs, seed_trials, strict=True)]
    infos, n_samples, w = np.asarray(infos), np.asarray(n_samples, float), np.asarray(w, float)
    added, gain_ratio, converged, r = 0, math.nan, False, 0
    sharpness = float(design.sharpness_schedule(steps)[-1])  # R's at the relaxation's end; D and A ignore it
    for r in range(1, int(rounds) + 1):
        info_design = np.asarray(design._design_info(jnp.asarray(w), jnp.asarray(infos)))
        g = gain_per_sample(info_design, infos, n_samples, scales, kind, sharpness)
        kappa = float(np.max(g))
        order = [i for i in np.argsort(-g) if seeds_all[i] is not None][: int(seeds_per_round)]
        shaped = refine_sequences(
            guesses, [seeds_all[i] for i in order], info_design, scales, sigmas, limits, free=free, kind=kind,
            sharpness=sharpness, kappa=abs(kappa) or 1.0, steps=ascent_steps,
        )  # fmt: skip
        # rounded as design.json stores them (what a rig plays), and their information once, as so played
        shaped = [(np.round(pw, 3), np.round(ang, 6)) for pw, ang in shaped]
        new_infos = _sequence_infos(guesses, shaped, free, sigmas)
        n_new = np.array([pw.size for pw, _ in shaped], float)
        g_new = gain_per_sample(info_design, new_infos, n_new, scales, kind, sharpness)
        gain_ratio = float(np.max(g_new) / kappa) if kappa > 0 else math.nan
        better = np.flatnonzero(g_new > (1.0 + tol) * kappa)
        say(f"sequence round {r}: best shaped gain per sample {gain_ratio:.3f} x the design's; {better.size} join")
        if better.size == 0:
            converged = True
            break
        for j in better:
            pw, ang = shaped[j]
            added += 1
            settings = {"angle_deg": ang.tolist(), "pulse_width_us": pw.tolist()}
            specs.append(design.TrialSpec("imposed_sequence", f"seq_r{r}_{added}_n{pw.size}", settings))
            seeds_all.append((pw, ang))
        infos = np.concatenate([infos, new_infos[:, better]], axis=1)
        n_samples = np.concatenate([n_samples, n_new[better]])
        share = np.concatenate([w * n_samples[: w.size], np.full(better.size, 0.02 * budget_samples)])
        w, _ = design.relaxed_design(infos, scales, n_samples, budget_samples, kind=kind, start=share / share.sum(), steps=steps)
    report = {"rounds": r, "added": added, "gain_ratio": gain_ratio, "converged": converged}
    return specs, infos, n_samples, w, report
