"""Parameter Modules of the muscle-skeleton system (docs/model.md, "Parameters").

Every fit-able number is a JAX array leaf (``eqx.field(converter=jnp.asarray)``)
so that ``jax.grad``, ``jax.vmap`` and ``eqx.filter_jit`` see it as data: a new
value never recompiles. Strings and knot counts are the only static parts.

Units are carried by the field names: s, deg, deg/s, N*m, deg/(N*m), us.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ._dtypes import as_array
from ._piecewise import HingeCurve, hinge_interp, relu

__all__ = [
    "Recruitment",
    "FAngle",
    "AbstractVelocityFactor",
    "TwoLine",
    "Dynamic",
    "PiecewiseVelocity",
    "Passive",
    "MuscleParams",
    "activation_step",
    "MAX_ABS_SLOPE_S_PER_DEG",
]

# The largest |h2| and |h3| (s/deg) a parameter set may hold: no muscle's slope, so a value
# beyond it says the data did not identify the slope. The parameter-file reader refuses it
# (`io`), and the classical procedure does not produce it (`identify.classical`).
MAX_ABS_SLOPE_S_PER_DEG = 10.0


def _array(x) -> Array:
    return as_array(x)


# Fitting coordinates (`unconstrain`/`constrain` of the velocity factors):
# scales that bring the slopes and the threshold to order one.
_FIT_SCALE_H_S_PER_DEG = 0.01
_FIT_SCALE_THR_DEG_PER_S = 10.0
# The two_line surrogate's smooth-max temperature (factor units) per deg/s of temperature.
_TWO_LINE_FV_PER_DEG_S = 0.01


def _logit(x):
    return jnp.log(x) - jnp.log1p(-x)


def _inv_softplus(x):
    x = jnp.asarray(x)
    return jnp.where(x > 30.0, x, jnp.log(jnp.expm1(jnp.maximum(x, 1e-12))))


def _smooth_max(x: Array, y: Array, temp: Array) -> Array:
    """``max(x, y)``, or at ``temp > 0`` the smooth ``max + temp*log1p(exp(-|x-y|/temp))``."""
    smooth = temp > 0
    safe = jnp.where(smooth, temp, 1.0)
    m = jnp.maximum(x, y)
    return jnp.where(smooth, m + safe * jnp.log1p(jnp.exp(-jnp.abs(x - y) / safe)), m)


def _positive_floor(x: Array) -> Array:
    """Knot values floored at a tiny positive fraction of their largest, so
    their log (the fitting coordinate of a non-negative curve) is finite."""
    return jnp.maximum(x, 1e-6 * jnp.maximum(jnp.max(x), 1e-3))


class Recruitment(eqx.Module):
    """Recruitment curve R_c (eq. 3): pulse width (us) -> recruitment u in [0, 1].

    Monotone piecewise linear through the knots; u = 0 at and below the first
    knot (the threshold), 1 at and above the last (saturation).

    **Fields:**
    - `pulse_width_us`: knots, shape `(n,)`, strictly increasing.
    - `u`: recruitment at the knots, shape `(n,)`, strictly increasing from 0 to 1.

    ```python
    rc = Recruitment([50.0, 200.0], [0.0, 1.0])
    rc(125.0)          # 0.5
    rc.inverse(0.5)    # 125.0
    ```
    """

    pulse_width_us: Array = eqx.field(converter=_array)
    u: Array = eqx.field(converter=_array)

    def __call__(self, pulse_width_us: Array) -> Array:
        """u for a pulse width (any shape, us)."""
        return hinge_interp(pulse_width_us, self.pulse_width_us, self.u)

    def inverse(self, u: Array) -> Array:
        """Pulse width (us) for a recruitment level; u is clipped to [0, 1] first,
        so ``inverse(0)`` is the threshold (first knot), not 0 us."""
        return hinge_interp(jnp.clip(u, 0.0, 1.0), self.u, self.pulse_width_us)


class FAngle(eqx.Module):
    """Angle-torque relation f_angle: maximal active torque (N*m) against angle.

    Piecewise linear through the knots, constant beyond the end knots.

    **Fields:**
    - `angle_deg`: knots, shape `(n,)`, strictly increasing.
    - `torque_Nm`: maximal active torque at the knots, shape `(n,)`, >= 0.
    """

    angle_deg: Array = eqx.field(converter=_array)
    torque_Nm: Array = eqx.field(converter=_array)

    def __call__(self, angle_deg: Array) -> Array:
        """f_angle(angle) in N*m (any shape)."""
        return hinge_interp(angle_deg, self.angle_deg, self.torque_Nm)

    def hinges(self) -> HingeCurve:
        """The same curve with its hinge coefficients computed once (see
        [`MuscleParams.with_hinges`][])."""
        return HingeCurve.from_knots(self.angle_deg, self.torque_Nm)


class AbstractVelocityFactor(eqx.Module):
    """Angular-velocity factor fv: the third factor of the muscle torque (eq. 1).

    A factor has one state scalar, at rest `rest_state` (0). For `dynamic` it
    is ``E = exp(-s/tau)``, with s the time since the velocity was last above
    the threshold (docs/model.md's s; s = +inf at rest is E = 0): carrying E
    instead of s makes each step a multiplication instead of an exp, and
    keeps gradients finite at rest. The other factors carry it unchanged.

    Concrete factors implement:
    - `__call__(v, state_prev, dt) -> (fv, state)`: the factor at velocity `v`
      (deg/s) after a step of `dt` seconds from `state_prev`, and the new state.
      The discrete model calls it with dt = T_sp; the continuous plant with
      the substep h.
    - `pieces(state_prev, dt) -> (lo, hi, c0, c1)`: fv as candidate linear pieces
      `c0 + c1*v` on `lo < v <= hi` (arrays of shape `(P,)`), used by the
      continuous plant's exact implicit solve. A piece counts where it lies
      in its interval and is the active one (it equals ``__call__``).
    - `fallback_velocity`: the velocity used when no piece holds a root
      (the jump of `dynamic` at its threshold).
    - `solve_implicit`: the continuous plant's substep solve, a closed form
      of `solve_by_pieces` or that method itself.

    For fitting (`diffmuscle.identify`), each factor also says which of its
    fields a fit may free (`fit_fields`), how they map to unconstrained reals
    (`unconstrain`, inverted by `constrain`: the constraints live with the
    factor), and gives `smooth`, a surrogate of itself that is smooth in its
    parameters at a temperature > 0 and exact at 0.
    """

    kind: ClassVar[str]
    fit_fields: ClassVar[dict[str, str]]
    """A fit's names for the free-able fields (`identify.FREE_NAMES`) -> field names."""
    has_solve_vjp: ClassVar[bool] = False
    """Whether the factor gives the reverse pass of its implicit solve
    (`solve_implicit_vjp`), which `diffmuscle.adjoint` uses."""

    @abc.abstractmethod
    def __call__(self, v: Array, state_prev: Array, dt: Array) -> tuple[Array, Array]:
        raise NotImplementedError

    @abc.abstractmethod
    def pieces(self, state_prev: Array, dt: Array) -> tuple[Array, Array, Array, Array]:
        raise NotImplementedError

    @property
    @abc.abstractmethod
    def fallback_velocity(self) -> Array:
        raise NotImplementedError

    @property
    def rest_state(self) -> float:
        """The state at rest (long after any movement): 0 (a Python float, so
        adding it keeps the caller's dtype)."""
        return 0.0

    def solve_by_pieces(self, alpha, beta, K, s_n, h):
        """Solve ``alpha*v + beta = K*fv(v)`` exactly on the pieces of fv.

        On each linear piece ``c0 + c1*v`` the root is
        ``(K*c0 - beta)/(alpha - K*c1)``; a root counts if it lies in its piece
        and that piece is the active one there. The smallest such root is
        taken (several exist only for a factor rising with v, h2 < 0); if none
        exists (the jump of `dynamic` at thr) ``v = fallback_velocity``.

        **Returns:** ``(v, fv, s)``: velocity (deg/s), the factor there, the
        factor's new state.
        """
        lo, hi, c0, c1 = self.pieces(s_n, h)
        denom = alpha - K * c1
        ok_denom = denom > 0.0
        root = (K * c0 - beta) / jnp.where(ok_denom, denom, 1.0)
        fv_at, _ = self(root, s_n, h)
        tol = 64.0 * jnp.finfo(jnp.result_type(root)).eps
        valid = ok_denom & (root > lo) & (root <= hi) & (c0 + c1 * root >= fv_at - tol * (1.0 + jnp.abs(fv_at)))
        v = jnp.min(jnp.where(valid, root, jnp.inf))
        v = jnp.where(jnp.any(valid), v, self.fallback_velocity)
        fv, s = self(v, s_n, h)
        return v, fv, s

    @abc.abstractmethod
    def solve_implicit(self, alpha, inv_alpha, beta, K, s_n, h):
        """The same solve as [`solve_by_pieces`][]: a closed form that does
        less work per substep, or `solve_by_pieces` itself. `inv_alpha` is
        ``1/alpha``."""
        raise NotImplementedError

    @abc.abstractmethod
    def unconstrain(self) -> AbstractVelocityFactor:
        """The same factor with its fields as unconstrained reals (the
        coordinates a fit moves, scaled to order one)."""
        raise NotImplementedError

    @abc.abstractmethod
    def constrain(self) -> AbstractVelocityFactor:
        """Inverse of [`unconstrain`][]: called on the unconstrained form,
        returns the factor in its natural units, constraints satisfied."""
        raise NotImplementedError

    @abc.abstractmethod
    def smooth(self, v: Array, state_prev: Array, dt: Array, temp_deg_per_s: Array) -> tuple[Array, Array]:
        """``__call__`` at temperature 0; at ``temp_deg_per_s > 0`` a surrogate
        smooth in the parameters (for annealed fits). Same returns as ``__call__``."""
        raise NotImplementedError

    @property
    @abc.abstractmethod
    def damping_slope_s_per_deg(self) -> Array | None:
        """Slope of the factor's decrease with shortening velocity (s/deg),
        used for the discrete model's stability warning; None if unknown."""
        raise NotImplementedError


class TwoLine(AbstractVelocityFactor):
    """The paper's original velocity factor (Fig. 10): fv = 1 for v <= 0, else
    ``max(1 - h3*v, h1 - h2*v, 0)``; the lines meet at ``(1-h1)/(h3-h2)``.

    **Fields:** `h1` (-), `h2_s_per_deg`, `h3_s_per_deg` (s/deg).
    """

    kind: ClassVar[str] = "two_line"
    fit_fields: ClassVar[dict[str, str]] = {"h1": "h1", "h2_s_per_deg": "h2_s_per_deg", "h3_s_per_deg": "h3_s_per_deg"}
    h1: Array = eqx.field(converter=_array)
    h2_s_per_deg: Array = eqx.field(converter=_array)
    h3_s_per_deg: Array = eqx.field(converter=_array)

    def __call__(self, v, s_prev, dt):
        line = relu(jnp.maximum(1.0 - self.h3_s_per_deg * v, self.h1 - self.h2_s_per_deg * v))
        return jnp.where(v <= 0.0, 1.0, line), s_prev

    def smooth(self, v, s_prev, dt, temp_deg_per_s):
        # the max of the two lines is the only kink in the parameters: smoothed
        t = jnp.asarray(temp_deg_per_s) * _TWO_LINE_FV_PER_DEG_S
        line = relu(_smooth_max(1.0 - self.h3_s_per_deg * v, self.h1 - self.h2_s_per_deg * v, t))
        return jnp.where(v <= 0.0, 1.0, line), s_prev

    def unconstrain(self):
        # 0 < h1 < 1 (logit); the slopes free reals
        return TwoLine(_logit(self.h1), self.h2_s_per_deg / _FIT_SCALE_H_S_PER_DEG, self.h3_s_per_deg / _FIT_SCALE_H_S_PER_DEG)

    def constrain(self):
        return TwoLine(
            jax.nn.sigmoid(self.h1), self.h2_s_per_deg * _FIT_SCALE_H_S_PER_DEG, self.h3_s_per_deg * _FIT_SCALE_H_S_PER_DEG
        )

    def pieces(self, s_prev, dt):
        inf = jnp.inf
        zero = jnp.zeros_like(self.h1)
        one = jnp.ones_like(self.h1)
        lo = jnp.stack([-inf * one, zero, zero, zero])
        hi = jnp.stack([zero, inf * one, inf * one, inf * one])
        c0 = jnp.stack([one, one, self.h1, zero])
        c1 = jnp.stack([zero, -self.h3_s_per_deg, -self.h2_s_per_deg, zero])
        return lo, hi, c0, c1

    @property
    def fallback_velocity(self):
        return jnp.zeros_like(self.h1)

    @property
    def damping_slope_s_per_deg(self):
        return self.h3_s_per_deg

    def solve_implicit(self, alpha, inv_alpha, beta, K, s_n, h):
        h1, h2, h3 = self.h1, self.h2_s_per_deg, self.h3_s_per_deg
        r0 = (K - beta) * inv_alpha  # fv = 1 (v <= 0)
        r1 = (K - beta) / (alpha + K * h3)  # fv = 1 - h3*v
        d2 = alpha + K * h2
        r2 = (K * h1 - beta) / jnp.where(d2 > 0.0, d2, 1.0)  # fv = h1 - h2*v
        r3 = -beta * inv_alpha  # fv = 0
        line1, line2 = 1.0 - h3 * r1, h1 - h2 * r1
        ok1 = (r1 > 0.0) & (line1 >= line2) & (line1 >= 0.0)
        line1, line2 = 1.0 - h3 * r2, h1 - h2 * r2
        ok2 = (d2 > 0.0) & (r2 > 0.0) & (line2 >= line1) & (line2 >= 0.0)
        ok3 = (r3 > 0.0) & (1.0 - h3 * r3 <= 0.0) & (h1 - h2 * r3 <= 0.0)
        v_pos = jnp.minimum(jnp.minimum(jnp.where(ok1, r1, jnp.inf), jnp.where(ok2, r2, jnp.inf)), jnp.where(ok3, r3, jnp.inf))
        v = jnp.where(r0 <= 0.0, r0, jnp.where(jnp.isfinite(v_pos), v_pos, 0.0))
        fv, s = self(v, s_n, h)
        return v, fv, s


class Dynamic(AbstractVelocityFactor):
    """The paper's modified velocity factor (eq. 19).

    If ``v > thr``: ``fv = max(h1 - h2*v, 0)`` and ``s = 0``; otherwise
    ``s = s_prev + dt`` and ``fv = 1 - (1-h1)*exp(-s/tau)``, for every
    ``v <= thr``, lengthening included (docs/model.md's choice). ``s = +inf``
    (rest) gives fv = 1. The state carried is ``E = exp(-s/tau)``: E = 1
    after a sample above thr, ``E*exp(-dt/tau)`` after one below, 0 at rest.

    **Fields:** `h1` (-), `h2_s_per_deg` (s/deg), `tau_s` (s),
    `thr_deg_per_s` (deg/s), and optionally `h3_s_per_deg` (kept for
    reference and the stability warning; not used by the factor).
    """

    kind: ClassVar[str] = "dynamic"
    has_solve_vjp: ClassVar[bool] = True
    fit_fields: ClassVar[dict[str, str]] = {
        "h1": "h1",
        "h2_s_per_deg": "h2_s_per_deg",
        "tau_s": "tau_s",
        "thr_deg_per_s": "thr_deg_per_s",
    }
    h1: Array = eqx.field(converter=_array)
    h2_s_per_deg: Array = eqx.field(converter=_array)
    tau_s: Array = eqx.field(converter=_array)
    thr_deg_per_s: Array = eqx.field(converter=_array)
    h3_s_per_deg: Array | None = eqx.field(default=None, converter=lambda x: None if x is None else as_array(x))

    def recovery(self, E: Array) -> Array:
        """The below-threshold factor ``1 - (1-h1)*E``, ``E = exp(-s/tau)``."""
        return 1.0 - (1.0 - self.h1) * E

    def above(self, v: Array) -> Array:
        """The above-threshold factor ``max(h1 - h2*v, 0)`` at velocity `v` (deg/s)."""
        return relu(self.h1 - self.h2_s_per_deg * v)

    def __call__(self, v, E_prev, dt):
        above = v > self.thr_deg_per_s
        # loop-invariant in a scan (dt and tau fixed): XLA hoists this exp
        E_below = E_prev * jnp.exp(-dt / self.tau_s)
        fv = jnp.where(above, self.above(v), self.recovery(E_below))
        return fv, jnp.where(above, 1.0, E_below)

    def smooth(self, v, E_prev, dt, temp_deg_per_s):
        # no surrogate: a fit searches thr over the gaps between recorded velocities
        # (and, with angle noise, through the smooth errors-in-variables likelihood)
        return self(v, E_prev, dt)

    def unconstrain(self):
        # 0 < h1 < 1 (logit), tau > 0 (log), thr >= 0 (softplus); h2 a free real; h3 is not fitted
        return Dynamic(
            _logit(self.h1),
            self.h2_s_per_deg / _FIT_SCALE_H_S_PER_DEG,
            jnp.log(self.tau_s),
            _inv_softplus(self.thr_deg_per_s / _FIT_SCALE_THR_DEG_PER_S),
            self.h3_s_per_deg,
        )

    def constrain(self):
        return Dynamic(
            jax.nn.sigmoid(self.h1),
            self.h2_s_per_deg * _FIT_SCALE_H_S_PER_DEG,
            jnp.exp(self.tau_s),
            _FIT_SCALE_THR_DEG_PER_S * jax.nn.softplus(self.thr_deg_per_s),
            self.h3_s_per_deg,
        )

    def pieces(self, E_prev, dt):
        inf = jnp.inf
        one = jnp.ones_like(self.h1)
        zero = jnp.zeros_like(self.h1)
        thr = self.thr_deg_per_s * one
        lo = jnp.stack([-inf * one, thr, thr])
        hi = jnp.stack([thr, inf * one, inf * one])
        c0 = jnp.stack([self.recovery(E_prev * jnp.exp(-dt / self.tau_s)) * one, self.h1 * one, zero])
        c1 = jnp.stack([zero, -self.h2_s_per_deg * one, zero])
        return lo, hi, c0, c1

    @property
    def fallback_velocity(self):
        return self.thr_deg_per_s

    def solve_implicit(self, alpha, inv_alpha, beta, K, E_n, h):
        h1, h2, thr = self.h1, self.h2_s_per_deg, self.thr_deg_per_s
        E_below = E_n * jnp.exp(-h / self.tau_s)
        F = self.recovery(E_below)
        r0 = (K * F - beta) * inv_alpha  # v <= thr: fv = F
        d1 = alpha + K * h2
        r1 = (K * h1 - beta) / jnp.where(d1 > 0.0, d1, 1.0)  # v > thr: fv = h1 - h2*v
        r2 = -beta * inv_alpha  # v > thr: fv = 0
        ok1 = (d1 > 0.0) & (r1 > thr) & (h1 - h2 * r1 >= 0.0)
        ok2 = (r2 > thr) & (h1 - h2 * r2 <= 0.0)
        # r0 <= thr < r1, r2 and r1, r2 cannot both hold: the order is the smallest root.
        v = jnp.where(r0 <= thr, r0, jnp.where(ok1, r1, jnp.where(ok2, r2, thr)))
        above = v > thr
        fv = jnp.where(above, relu(h1 - h2 * v), F)
        return v, fv, jnp.where(above, 1.0, E_below)

    def solve_implicit_vjp(self, q, alpha, inv_alpha, beta, K, E_n, v, ct_v, ct_fv, ct_E):
        """The reverse pass of [`solve_implicit`][] at its solution `v`, with
        ``q = exp(-h/tau)`` given: the cotangents of its inputs from those of
        its outputs ``(v, fv, E)``. Derivatives are those of the active piece
        (the root's branch read off `v`), as reverse mode of `solve_implicit`
        gives them.

        **Returns:** the cotangents of ``(alpha, inv_alpha, beta, K, E_n)``
        and of ``(h1, h2_s_per_deg, thr_deg_per_s, q)``, arrays of `v`'s shape.
        """
        h1, h2, thr = self.h1, self.h2_s_per_deg, self.thr_deg_per_s
        E_below = E_n * q
        F = self.recovery(E_below)
        above = v > thr
        line = h1 - h2 * v
        r1 = above & (line > 0.0)  # fv = h1 - h2*v
        r2 = above & ~(line > 0.0)  # fv = 0
        r0 = ~above & (v != thr)  # fv = F, the root below thr (not the fallback v = thr)
        # fv = relu(h1 - h2*v) above thr: its cotangent reaches v, h1 and h2 (relu's 1/2 at 0)
        ct_line = jnp.where(above, jnp.where(line > 0.0, ct_fv, jnp.where(line < 0.0, 0.0, 0.5 * ct_fv)), 0.0)
        g = ct_v - h2 * ct_line
        ct_F = jnp.where(above, 0.0, ct_fv)
        inv_d1 = 1.0 / jnp.where(r1, alpha + K * h2, 1.0)
        ct_K = jnp.where(r0, g * F * inv_alpha, jnp.where(r1, g * line * inv_d1, 0.0))
        ct_F = ct_F + jnp.where(r0, g * K * inv_alpha, 0.0)
        ct_beta = jnp.where(r1, -g * inv_d1, jnp.where(r0 | r2, -g * inv_alpha, 0.0))
        ct_inv_alpha = jnp.where(r0, g * (K * F - beta), jnp.where(r2, -g * beta, 0.0))
        ct_alpha = jnp.where(r1, -g * v * inv_d1, 0.0)
        ct_h1 = ct_line + jnp.where(r1, g * K * inv_d1, 0.0) + E_below * ct_F
        ct_h2 = -v * ct_line - jnp.where(r1, g * K * v * inv_d1, 0.0)
        ct_thr = jnp.where(~above & ~r0, g, 0.0)
        ct_E_below = jnp.where(above, 0.0, ct_E) - (1.0 - h1) * ct_F
        return (ct_alpha, ct_inv_alpha, ct_beta, ct_K, q * ct_E_below), (ct_h1, ct_h2, ct_thr, E_n * ct_E_below)

    @property
    def damping_slope_s_per_deg(self):
        return self.h3_s_per_deg


class PiecewiseVelocity(AbstractVelocityFactor):
    """A free-form velocity factor for fitting: fv = 1 for v <= 0; for v > 0
    linear interpolation over the knots, constant beyond the end knots.

    **Fields:**
    - `velocity_deg_per_s`: knots, shape `(m,)`, strictly increasing, first >= 0.
    - `factor`: fv at the knots, shape `(m,)`, >= 0.
    """

    kind: ClassVar[str] = "piecewise"
    fit_fields: ClassVar[dict[str, str]] = {"f_velocity": "factor"}
    velocity_deg_per_s: Array = eqx.field(converter=_array)
    factor: Array = eqx.field(converter=_array)

    def __call__(self, v, s_prev, dt):
        fv = hinge_interp(v, self.velocity_deg_per_s, self.factor)
        return jnp.where(v <= 0.0, 1.0, fv), s_prev

    def smooth(self, v, s_prev, dt, temp_deg_per_s):
        # linear in its knot values already: no surrogate needed
        return self(v, s_prev, dt)

    def unconstrain(self):
        # knot values >= 0 (log, a zero knot floored to a tiny positive one); the knots stay
        return PiecewiseVelocity(self.velocity_deg_per_s, jnp.log(_positive_floor(self.factor)))

    def constrain(self):
        return PiecewiseVelocity(self.velocity_deg_per_s, jnp.exp(self.factor))

    def pieces(self, s_prev, dt):
        x, f = self.velocity_deg_per_s, self.factor
        inf = jnp.full((1,), jnp.inf, x.dtype)
        slopes = jnp.diff(f) / jnp.diff(x)
        zero1 = jnp.zeros((1,), x.dtype)
        # (-inf, 0]: 1;  (0, x0]: f0;  (x_i, x_{i+1}]: lines;  (x_{m-1}, inf): f_{m-1}
        lo = jnp.concatenate([-inf, zero1, x[:-1], x[-1:]])
        hi = jnp.concatenate([zero1, x[:1], x[1:], inf])
        c0 = jnp.concatenate([zero1 + 1.0, f[:1], f[:-1] - slopes * x[:-1], f[-1:]])
        c1 = jnp.concatenate([zero1, zero1, slopes, zero1])
        return lo, hi, c0, c1

    @property
    def fallback_velocity(self):
        return jnp.zeros((), self.velocity_deg_per_s.dtype)

    def solve_implicit(self, alpha, inv_alpha, beta, K, s_n, h):
        return self.solve_by_pieces(alpha, beta, K, s_n, h)

    @property
    def damping_slope_s_per_deg(self):
        slopes = jnp.diff(self.factor) / jnp.diff(self.velocity_deg_per_s)
        return jnp.max(-slopes)


class Passive(eqx.Module):
    """Linear passive torque (eq. 6): ``M_p = M_p0 - angle/C_p`` (N*m).

    **Fields:** `M_p0_Nm` (N*m, the passive torque at angle 0),
    `C_p_deg_per_Nm` (> 0, deg/(N*m)).
    """

    M_p0_Nm: Array = eqx.field(converter=_array)
    C_p_deg_per_Nm: Array = eqx.field(converter=_array)

    def __call__(self, angle_deg: Array) -> Array:
        # A product with the reciprocal, not a quotient: inside a scan the
        # reciprocal is loop-invariant, and reverse mode then transposes a
        # product at every sample instead of a division.
        return self.M_p0_Nm - angle_deg * (1.0 / self.C_p_deg_per_Nm)


class MuscleParams(eqx.Module):
    """A complete parameter set of the three-factor muscle model.

    **Fields:**
    - `T_sp_s`: stimulus period = time step (s).
    - `a`: activation pole of eq. (2), 0 < a < 1.
    - `recruitment`: [`Recruitment`][].
    - `f_angle`: [`FAngle`][] (inside a simulation loop, its `HingeCurve`;
      see [`with_hinges`][]).
    - `f_velocity`: a velocity factor ([`TwoLine`][], [`Dynamic`][],
      [`PiecewiseVelocity`][]).
    - `passive`: [`Passive`][].

    Read and write with `diffmuscle.io.read_params` / `write_params`.
    """

    T_sp_s: Array = eqx.field(converter=_array)
    a: Array = eqx.field(converter=_array)
    recruitment: Recruitment
    f_angle: FAngle | HingeCurve
    f_velocity: AbstractVelocityFactor
    passive: Passive

    def with_hinges(self) -> MuscleParams:
        """The same parameters with `f_angle` as a precomputed `HingeCurve`
        (the same function of the angle). Simulators call this once before
        their scan so the loop does no knot arithmetic: in reverse mode that
        arithmetic would otherwise be transposed at every sample (README,
        "Measured performance")."""
        if isinstance(self.f_angle, HingeCurve):
            return self
        return eqx.tree_at(lambda p: p.f_angle, self, self.f_angle.hinges())

    @property
    def f_an_hz(self) -> Array:
        """Activation bandwidth ``-ln(a)/(2*pi*T_sp)`` in Hz."""
        return -jnp.log(self.a) / (2.0 * jnp.pi * self.T_sp_s)

    def activation_step(self, A1: Array, A2: Array, u_prev: Array) -> Array:
        """Eq. (2) with this set's pole (see [`activation_step`][])."""
        return activation_step(self.a, A1, A2, u_prev)


def activation_step(a: Array, A1: Array, A2: Array, u_prev: Array) -> Array:
    """Eq. (2): ``A_k = 2a*A_{k-1} - a^2*A_{k-2} + (1-a)^2*u_{k-1}`` for the
    activation pole `a` (0 < a < 1); any shapes that broadcast."""
    return 2.0 * a * A1 - a * a * A2 + (1.0 - a) ** 2 * u_prev
