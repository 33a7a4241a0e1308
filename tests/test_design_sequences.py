"""Shaped imposed sequences: the gain per sample against finite differences
of the criterion, the equivalence theorem at a relaxed optimum, the rig's
limits kept exactly, the library's growth, and sequences in design.json."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from diffmuscle import design, design_sequences, protocols
from diffmuscle.simulate import simulate_imposed

SIGMA = 0.0025
RIG = design.RigLimits(pulse_width_us=(50.0, 200.0), angle_deg=(80.0, 130.0), ramp_speed_deg_per_s=(5.0, 40.0))


def _library(truth):
    # every parameter identified: a train at each recruitment knot (us), a burst at each f_angle knot (deg)
    rest = {"rest_before_s": 0.5, "rest_after_s": 0.5}
    trials = [
        protocols.isometric_train(truth, pw, ang, duration_s=1.0, **rest)
        for pw, ang in ((75.0, 85.0), (100.0, 95.0), (125.0, 115.0), (150.0, 100.0), (175.0, 110.0))
    ]
    trials += [protocols.isometric_burst(truth, ang, duration_s=1.0, **rest) for ang in (80.0, 90.0, 100.0, 110.0, 120.0, 130.0)]
    trials += [
        protocols.isokinetic_ramp(truth, 20.0, isometric_s=1.0, hold_s=1.0),
        protocols.isokinetic_ramp(truth, -20.0, isometric_s=1.0, hold_s=1.0),
        protocols.passive_sinusoid(truth, duration_s=4.0),
    ]
    infos = design.trial_information(truth, trials, design.DESIGN_NAMES, SIGMA)
    return trials, infos[None], np.array([t.n_samples for t in trials], float)


@pytest.mark.parametrize("kind", ["D", "A", "R"])
def test_gain_per_sample_is_the_criterions_derivative(truth, kind):
    trials, infos, n = _library(truth)
    scales = design.parameter_scales(truth, design.DESIGN_NAMES)[None]
    if kind == "R":
        scales = design.predicted_standard_errors(infos[0].sum(axis=0))[None]
    w = np.linspace(1.0, 2.0, n.size)
    I = np.einsum("c,gcpq->gpq", w, infos)
    g = design_sequences.gain_per_sample(I, infos, n, scales, kind, sharpness=50.0)

    def crit(M):
        return float(design.criterion(jnp.asarray(M), jnp.asarray(scales), kind, 50.0))

    eps = 1e-4
    fd = np.array([(crit(I + eps * infos[:, c]) - crit(I - eps * infos[:, c])) / (2 * eps) / n[c] for c in range(n.size)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-12 * np.max(np.abs(fd)))


def test_relaxed_optimum_meets_the_equivalence_theorem(truth):
    # at the optimum the trials in the design share the largest gain per sample
    trials, infos, n = _library(truth)
    scales = design.parameter_scales(truth, design.DESIGN_NAMES)[None]
    w, _ = design.relaxed_design(infos, scales, n, 1500.0, kind="D", steps=4000, lr=0.05)
    g = design_sequences.gain_per_sample(np.einsum("c,gcpq->gpq", w, infos), infos, n, scales, "D")
    used = w * n > 0.02 * 1500.0
    assert used.sum() >= 3
    # D's gain per sample at the optimum is p / budget for every trial in the design (Kiefer-Wolfowitz)
    p = infos.shape[-1]
    np.testing.assert_allclose(g[used], p / 1500.0, rtol=0.02)
    assert np.max(g) <= p / 1500.0 * 1.02


def test_imposed_sequence_is_the_model_along_its_inputs(truth):
    rng = np.random.default_rng(3)
    ang = 100.0 + np.cumsum(rng.normal(0.0, 1.0, 37))
    pw = np.where(np.arange(37) < 5, 0.0, rng.uniform(60.0, 220.0, 37))
    t = protocols.imposed_sequence(truth, ang, pw, name="s")
    out = simulate_imposed(truth, jnp.asarray(ang), truth.recruitment(jnp.asarray(pw)))
    np.testing.assert_allclose(t.torque_Nm, np.asarray(out.torque_Nm), rtol=0, atol=1e-13)
    # without stimulation it is the passive line exactly
    quiet = protocols.imposed_sequence(truth, ang, np.zeros(37))
    np.testing.assert_allclose(
        quiet.torque_Nm, float(truth.passive.M_p0_Nm) - ang / float(truth.passive.C_p_deg_per_Nm), atol=1e-15
    )
    with pytest.raises(ValueError, match="one length"):
        protocols.imposed_sequence(truth, ang, pw[:-1])
    # the first stimulated sample, negated: the reader's pulse-width limit names it
    with pytest.raises(protocols.SettingError, match=rf"pulse_width_us\[5\]: {-pw[5]:g} is outside \[0, 100000\] us"):
        protocols.imposed_sequence(truth, ang, -pw)


def _other_muscle(truth):
    # a second guess: slower recovery, a weaker and shifted angle curve, the passive line stiffer
    p = eqx.tree_at(lambda q: q.f_velocity.tau_s, truth, 1.3 * truth.f_velocity.tau_s)
    p = eqx.tree_at(lambda q: q.f_angle.torque_Nm, p, 0.8 * jnp.roll(truth.f_angle.torque_Nm, 1))
    return eqx.tree_at(lambda q: q.passive.C_p_deg_per_Nm, p, 0.7 * truth.passive.C_p_deg_per_Nm)


@pytest.mark.parametrize("n_guesses", [1, 2])
def test_shaped_sequences_keep_the_rig_limits_and_gain(truth, n_guesses):
    # with two guesses (a family design) every guess's information is taken over one stacked batch
    guesses = [truth, _other_muscle(truth)][:n_guesses]
    libs = [_library(g) for g in guesses]
    trials, n = libs[0][0], libs[0][2]
    infos = np.concatenate([lib[1] for lib in libs])
    scales = np.stack([design.predicted_standard_errors(i.sum(axis=0)) for i in infos])
    w, _ = design.relaxed_design(infos, scales, n, 800.0, kind="R", steps=600)
    I = np.einsum("c,gcpq->gpq", w, infos)
    g = design_sequences.gain_per_sample(I, infos, n, scales, "R")
    seeds = [(t.pulse_width_us, t.angle_deg) for t in trials]
    shaped = design_sequences.refine_sequences(
        guesses, seeds, I, scales, [SIGMA] * n_guesses, RIG, kind="R", kappa=float(g.max()), steps=150
    )  # fmt: skip
    step = RIG.ramp_speed_deg_per_s[1] * float(truth.T_sp_s)
    for (pw0, _), (pw, ang) in zip(seeds, shaped, strict=True):
        assert pw.shape == pw0.shape == ang.shape
        np.testing.assert_array_equal(pw == 0, pw0 == 0)  # the on/off timing is the seed's
        on = pw[pw > 0]
        assert np.all((on >= 50.0 - 1e-9) & (on <= 200.0 + 1e-9))
        assert ang.min() >= 80.0 - 1e-9 and ang.max() <= 130.0 + 1e-9
        assert np.max(np.abs(np.diff(ang))) <= step + 1e-9
    # each guess's information of the shaped sequences, computed trial by trial, one guess at a time
    new_infos = np.stack(
        [
            design.trial_information(
                gs, [protocols.imposed_sequence(gs, ang, pw) for pw, ang in shaped], design.DESIGN_NAMES, SIGMA
            )
            for gs in guesses
        ]
    )
    # ... equal to the batch the ascent differentiates (all guesses stacked, the sequences padded and masked)
    N = max(pw.size for pw, _ in shaped)
    pad = [np.pad(x, (0, N - x.size), mode="edge") for pair in shaped for x in pair]
    valid = np.stack([np.arange(N) < pw.size for pw, _ in shaped]).astype(float)
    batched = design_sequences._information(
        design_sequences._stack(guesses), jnp.asarray(np.stack(pad[0::2])), jnp.asarray(np.stack(pad[1::2])),
        jnp.asarray(valid), design.DESIGN_NAMES, jnp.full(n_guesses, SIGMA),
    )  # fmt: skip
    np.testing.assert_allclose(np.asarray(batched), new_infos, rtol=1e-9, atol=1e-12 * np.abs(new_infos).max())
    g_new = design_sequences.gain_per_sample(I, new_infos, n, scales, "R")
    # gradient ascent from each seed: never worse than the seed (up to the tanh edge), better for the best
    assert np.all(g_new >= g - 1e-3 * g.max())
    assert g_new.max() > 1.05 * g.max()


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"angle_deg": [90.0, 91.0, 92.0]}, "exactly angle_deg and pulse_width_us"),
        ({"angle_deg": [90.0, 91.0], "pulse_width_us": [0.0, 0.0]}, "3 to"),
        ({"angle_deg": [90.0, "x", 92.0], "pulse_width_us": [0.0, 0.0, 0.0]}, r"angle_deg\[1\]"),
        ({"angle_deg": [90.0, 91.0, 92.0], "pulse_width_us": [0.0, -5.0, 0.0]}, r"pulse_width_us\[1\]"),
        ({"angle_deg": [90.0, 91.0, 92.0], "pulse_width_us": [0.0, 0.0, 0.0, 0.0]}, "differ in length"),
    ],
)
def test_bad_sequences_in_design_json_name_the_field(settings, match):
    summary = {"trials": [{"kind": "imposed_sequence", "name": "seq", "settings": settings, "repetitions": 1}]}
    with pytest.raises(ValueError, match=match):
        design.specs_from_dict(summary, source="d.json")
