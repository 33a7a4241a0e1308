"""Shared test fixtures: small parameter sets built in code (independent of fits/)."""

from __future__ import annotations

import contextlib

from diffmuscle import Dynamic, FAngle, MuscleParams, Passive, Recruitment, TwoLine

RC_PW = [50.0, 75.0, 100.0, 125.0, 150.0, 175.0, 200.0]
RC_U = [0.0, 0.06, 0.2, 0.45, 0.72, 0.92, 1.0]
FA_ANG = [80.0, 90.0, 100.0, 110.0, 120.0, 130.0]
FA_TQ = [0.2, 0.24, 0.25, 0.23, 0.19, 0.14]


def make_params(kind: str = "dynamic", a: float = 0.22, h2: float = 0.002) -> MuscleParams:
    """A cat-soleus-like parameter set (Table I-B magnitudes)."""
    if kind == "dynamic":
        fvel = Dynamic(0.7, h2, 1.0, 8.0, 0.03)
    elif kind == "two_line":
        fvel = TwoLine(0.7, h2, 0.03)
    else:
        raise ValueError(kind)
    return MuscleParams(0.1, a, Recruitment(RC_PW, RC_U), FAngle(FA_ANG, FA_TQ), fvel, Passive(0.05, 1000.0))


@contextlib.contextmanager
def compiled_names():
    """Yield a list that fills, inside the block, with the name of every
    program JAX compiles (``jit(NAME)``), from empty caches: eager
    operations show as their primitive's name (``multiply``, ``squeeze``)."""
    import logging

    import jax

    names: list[str] = []

    class Names(logging.Handler):
        def emit(self, record):
            message = record.getMessage()
            if message.startswith("Compiling jit("):
                names.append(message.split()[1][4:-1])

    handler = Names()
    logger = logging.getLogger("jax._src.interpreters.pxla")
    logger.addHandler(handler)
    jax.clear_caches()
    try:
        with jax.log_compiles(True):
            yield names
    finally:
        logger.removeHandler(handler)


def synthetic_experiment(truth, **kwargs):
    """`protocols.identification_experiment(truth, **kwargs)` without its
    StabilityWarning: family truths with h2 < 0 warn of negative damping when
    synthesised, and the tests that fit them are not about that warning."""
    import warnings

    from diffmuscle.protocols import identification_experiment
    from diffmuscle.simulate import StabilityWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StabilityWarning)
        return identification_experiment(truth, **kwargs)


def one_protocol(truth, protocol, noise_angle_deg=0.0, seed=11):
    """Methods B's trials of one protocol (``"load"``, ``"imposed"``, ...) of
    `truth`'s synthetic experiment; torque noise 1 % where there is angle noise."""
    import dataclasses

    ex = synthetic_experiment(
        truth, noise_angle_deg=noise_angle_deg, noise_torque_frac=0.01 if noise_angle_deg else 0.0, seed=seed
    )
    return dataclasses.replace(ex, trials=tuple(t for t in ex.trials if t.protocol == protocol))
