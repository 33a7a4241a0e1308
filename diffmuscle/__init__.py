"""diffmuscle: identification and control of electrically stimulated muscle in JAX,
after Veltink, Chizeck, Crago & El-Bialy, IEEE TBME 39(4), 1992.

float64: identification and the tests need it. Call
``jax.config.update("jax_enable_x64", True)`` before building parameters
(the `diffmuscle` command does this itself); batch studies may run in float32.

The names below are imported on first use (PEP 562), so that importing the
package (``diffmuscle --version``, ``--help``) does not import JAX.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# public name -> the submodule that defines it
_EXPORTS = {
    "DiscreteLoad": "load",
    "NaturalLoad": "load",
    "SecondOrderLoad": "load",
    "discretise": "load",
    "impulse_invariant": "load",
    "Sample": "model",
    "Dynamic": "params",
    "FAngle": "params",
    "MuscleParams": "params",
    "Passive": "params",
    "PiecewiseVelocity": "params",
    "Recruitment": "params",
    "TwoLine": "params",
    "ContinuousPlant": "plant",
    "DiscretePlant": "plant",
    "StabilityWarning": "simulate",
    "simulate_imposed": "simulate",
    "simulate_load": "simulate",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:
    from .load import DiscreteLoad as DiscreteLoad
    from .load import NaturalLoad as NaturalLoad
    from .load import SecondOrderLoad as SecondOrderLoad
    from .load import discretise as discretise
    from .load import impulse_invariant as impulse_invariant
    from .model import Sample as Sample
    from .params import Dynamic as Dynamic
    from .params import FAngle as FAngle
    from .params import MuscleParams as MuscleParams
    from .params import Passive as Passive
    from .params import PiecewiseVelocity as PiecewiseVelocity
    from .params import Recruitment as Recruitment
    from .params import TwoLine as TwoLine
    from .plant import ContinuousPlant as ContinuousPlant
    from .plant import DiscretePlant as DiscretePlant
    from .simulate import StabilityWarning as StabilityWarning
    from .simulate import simulate_imposed as simulate_imposed
    from .simulate import simulate_load as simulate_load
