"""The configuration of `diffmuscle reproduce`: the paper's Table II, Table
I-B's spreads and [`ReproduceConfig`][] (sizes of the full and quick runs).

Choices made here (the paper does not give them):
- Perturbation: each Table I-B parameter of the plant is ``truth + sd*z``
  with ``z ~ N(0, 1)`` clipped to ``[-clip_sd, clip_sd]`` (default 2), the
  activation pole through ``f_an``; ``spread_scale`` multiplies every sd.
  f_angle, the recruitment curve and thr have no spread in Table I-B and
  are not perturbed (the identification error still changes them in the
  models).
- The loads' nominal angles put the *truth's* rest angle at
  `rest_angle_deg` (90 deg: the ramp to 115 deg stays inside f_angle's
  knots); a perturbed plant rests a few degrees away, and the reference
  starts from its own rest angle, measured before the trial as in the paper.
- The passive line turns about `passive_pivot_deg` (100 deg) when C_p is
  perturbed (see `reproduce.perturb_truth`): Table I-B's C_p spread (40 % in
  experiment III) applied independently of M_p0 changes the passive torque
  at the working angles by up to 0.04 N*m (16 % of the maximal active
  torque), which alone gives the open-loop compensators 3-5 deg rms;
  ``passive_pivot_deg=None`` restores independent errors.
- Excursion: the truth's maximal torque (0.25 N*m, times h1 = 0.6 while
  shortening) cannot hold 25 deg against the stiffest loads (C = 100 needs
  0.26 N*m at the top): per load the excursion is reduced in 2.5 deg steps
  until the compensator's input on the dynamic model stays <= 0.9 (10 deg
  for C = 100, 25 deg elsewhere), so saturation does not mask the controllers.
- The controllers know the load exactly (C, zeta, f_n, phi_nom). Their model
  discretises it gain-matched by default (`model_transform`): the paper's
  impulse-invariant transform has a static gain of only 0.6-0.83 C at
  3-4 Hz, an error that then dominates both compensators (A and B tie at
  about 1.6 deg rms). ``model_transform="impulse"`` runs the paper's.
- Noise on the measured angle is drawn once per trial and shared by the
  four controllers, so the sign test compares them on the same trials.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from ..errors import InputError
from ..protocols import PAPER_LOADS

__all__ = ["CONTROLLERS", "PAPER_TABLE_II", "TABLE_I_B_SPREADS", "ReproduceConfig"]

# Table II of the paper: rms error (deg), mean and s.d. over the cat experiments.
PAPER_TABLE_II: dict[str, dict[str, Any]] = {
    "A": {"label": "original compensator", "mean_deg": 2.7, "sd_deg": 1.0},
    "B": {"label": "modified compensator", "mean_deg": 1.6, "sd_deg": 0.8},
    "C": {"label": "PID", "mean_deg": 1.5, "sd_deg": 0.4},
    "D": {"label": "modified compensator + PID", "mean_deg": 1.0, "sd_deg": 0.3},
}
CONTROLLERS = ("A", "B", "C", "D")

# Table I-B, experiment III (the truth cat_soleus_default is its means): s.d.
# of each parameter over that experiment's identifications.
TABLE_I_B_SPREADS: dict[str, float] = {
    "M_p0_Nm": 0.006,
    "C_p_deg_per_Nm": 800.0,
    "h1": 0.01,
    "h2_s_per_deg": 0.002,
    "h3_s_per_deg": 0.01,
    "f_an_hz": 0.2,
    "tau_s": 0.05,
}


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Everything `run_reproduce` needs; `ReproduceConfig.full()` (the default
    of the command) and `ReproduceConfig.quick()` (the test suite's) fix the sizes.

    **Fields:**
    - `seed`: seeds the identification noise, the perturbations and the
      closed-loop noise (independent streams).
    - `truth`: name of a shipped parameter set (`io.shipped_params`).
    - `noise_angle_deg`, `noise_torque_frac`: identification noise (deg; fraction
      of the maximal isometric torque).
    - `ident_loads`, `ident_ramp_velocities_deg_per_s`, `ident_u_levels`: the
      identification protocol's loads (experiment.json load dicts), ramp
      velocities and loaded-train levels (None: the protocol's defaults).
    - `fit_max_iter`: L-BFGS steps per phase of the gradient fits.
    - `C_deg_per_Nm`, `zeta`, `f_n_hz`: the grid of Table I-A loads (crossed).
    - `rest_angle_deg`: the truth's rest angle on every load (sets phi_nom).
    - `n_perturbations`: perturbed plants per load (the same plants on every load).
    - `spreads`: parameter -> s.d. (Table I-B units), `spread_scale`, `clip_sd`.
    - `control_noise_deg`: sd of the noise on the angle the controllers see.
    - `n_sub`: continuous-plant substeps per stimulus period.
    - `N`: samples of the paper-like reference (150: 15 s).
    - `figure_load`: the load (C, zeta, f_n) whose trial (unperturbed plant 0)
      Figs. 11-14 show; the nearest of the grid is used.
    - `burst_loads`: loads of the Fig. 7 burst responses.
    - `model_transform`: how the controllers' model discretises the load:
      ``"gain_matched"`` (default; see the module docstring) or ``"impulse"``
      (the paper's impulse-invariant transform, static gain 0.6-0.97 C).
    - `excursion_deg`, `excursion_step_deg`, `max_u_feedforward`: the ramp's
      excursion, reduced in steps per load until the compensator's input on
      the model stays <= `max_u_feedforward` (see `reproduce.choose_excursions`).
    - `perturbation_draw`: ``"uniform"`` (z uniform in [-1, 1]: within the
      spreads) or ``"normal"`` (clipped at `clip_sd`).
    - `passive_pivot_deg`: see `reproduce.perturb_truth`.
    - `quick`: a label only (recorded in results.json).
    - `threads`: run the two fits, and the four closed-loop batches, in two threads.
    """

    seed: int = 0
    truth: str = "cat_soleus_default"
    noise_angle_deg: float = 0.02
    noise_torque_frac: float = 0.01
    ident_loads: tuple | None = None
    ident_ramp_velocities_deg_per_s: tuple | None = None
    ident_u_levels: tuple | None = None
    fit_max_iter: int = 3000
    C_deg_per_Nm: tuple = (100.0, 200.0, 300.0, 400.0)
    zeta: tuple = (1.0, 2.0)
    f_n_hz: tuple = (1.0, 2.0, 3.0, 4.0)
    rest_angle_deg: float = 90.0
    n_perturbations: int = 8
    spreads: tuple = tuple(TABLE_I_B_SPREADS.items())
    spread_scale: float = 1.0
    perturbation_draw: str = "uniform"
    passive_pivot_deg: float | None = 100.0
    clip_sd: float = 2.0
    control_noise_deg: float = 0.02
    n_sub: int = 10
    N: int = 150
    model_transform: str = "gain_matched"
    excursion_deg: float = 25.0
    excursion_step_deg: float = 2.5
    max_u_feedforward: float = 0.9
    figure_load: tuple = (200.0, 1.0, 2.0)
    burst_loads: tuple = ((100.0, 1.0, 1.0), (200.0, 2.0, 2.0), (400.0, 1.0, 4.0))
    quick: bool = False
    threads: bool = True

    def __post_init__(self):
        def bad(field, msg):
            raise InputError(f"reproduce config: {field}: {msg}")

        if self.n_perturbations < 1:
            bad("n_perturbations", f"must be >= 1, got {self.n_perturbations}")
        for name in ("C_deg_per_Nm", "zeta", "f_n_hz"):
            vals = getattr(self, name)
            if len(vals) < 1 or any(not (math.isfinite(v) and v > 0) for v in vals):
                bad(name, f"needs at least one value, all finite and > 0; got {list(vals)}")
        for name in ("noise_angle_deg", "noise_torque_frac", "control_noise_deg", "spread_scale", "clip_sd"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                bad(name, f"must be finite and >= 0, got {v}")
        unknown = sorted(set(dict(self.spreads)) - set(TABLE_I_B_SPREADS))
        if unknown:
            bad("spreads", f"unknown parameter(s) {', '.join(unknown)}; choose from {', '.join(TABLE_I_B_SPREADS)}")
        if self.n_sub < 1:
            bad("n_sub", f"must be >= 1, got {self.n_sub}")
        if self.N < 60:
            bad("N", f"the paper-like reference needs at least 60 samples (two ramps and holds), got {self.N}")
        if self.perturbation_draw not in ("uniform", "normal"):
            bad("perturbation_draw", f"must be uniform or normal, got {self.perturbation_draw!r}")
        if self.model_transform not in ("impulse", "gain_matched"):
            bad("model_transform", f"must be impulse or gain_matched, got {self.model_transform!r}")
        if not (0 < self.excursion_step_deg <= self.excursion_deg):
            bad("excursion_step_deg", f"must lie in (0, excursion_deg], got {self.excursion_step_deg}")
        if not (0 < self.max_u_feedforward <= 1):
            bad("max_u_feedforward", f"must lie in (0, 1], got {self.max_u_feedforward}")
        if self.fit_max_iter < 1:
            bad("fit_max_iter", f"must be >= 1, got {self.fit_max_iter}")

    @classmethod
    def full(cls, seed: int = 0, **changes) -> ReproduceConfig:
        """The default run: 32 loads (C 100-400, zeta 1 and 2, f_n 1-4 Hz) x 8
        perturbed plants = 256 trials per controller; the full identification set."""
        return cls(seed=seed, quick=False, **changes)

    @classmethod
    def quick_config(cls, seed: int = 0, **changes) -> ReproduceConfig:
        """A smaller run (`--quick`, the test suite's): 8 loads (C 100 and
        400, zeta 1 and 2, f_n 1 and 4 Hz) x 3 plants = 24 trials per
        controller; a reduced identification set (3 loads, 6 ramps, 3 trains)."""
        base = dict(
            seed=seed,
            quick=True,
            ident_loads=tuple(PAPER_LOADS[:3]),
            ident_ramp_velocities_deg_per_s=(-10.0, 3.0, 6.0, 12.0, 20.0, 40.0),
            ident_u_levels=(0.3, 0.5, 0.7),
            fit_max_iter=400,
            C_deg_per_Nm=(100.0, 400.0),
            zeta=(1.0, 2.0),
            f_n_hz=(1.0, 4.0),
            n_perturbations=3,
            burst_loads=((100.0, 1.0, 1.0), (400.0, 1.0, 4.0)),
        )
        base.update(changes)
        return cls(**base)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["spreads"] = dict(self.spreads)
        for k in ("ident_loads",):
            d[k] = None if d[k] is None else [dict(x) for x in d[k]]
        return d
