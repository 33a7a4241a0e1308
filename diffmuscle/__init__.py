"""diffmuscle: identification and control of electrically stimulated muscle in JAX,
after Veltink, Chizeck, Crago & El-Bialy, IEEE TBME 39(4), 1992.

float64: identification and the tests need it. Call
``jax.config.update("jax_enable_x64", True)`` before building parameters
(the `diffmuscle` command does this itself); batch studies may run in float32.
"""

from .load import DiscreteLoad as DiscreteLoad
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

__version__ = "0.1.0"
