"""The package's error and warning classes, importable by any module
(numerics included) without importing I/O or JAX."""

from __future__ import annotations

__all__ = ["InputError", "StabilityWarning", "ReferenceRangeWarning", "TuningWarning"]


class InputError(ValueError):
    """Bad input: the message names the file, trial, field or row.

    The command line prints it as one line and exits with status 2.
    """


class StabilityWarning(UserWarning):
    """The simulated system is likely to run away or go into a limit cycle."""


class ReferenceRangeWarning(UserWarning):
    """The reference leaves the angle range where f_angle has knots."""


class TuningWarning(UserWarning):
    """The target overshoot was not reached within the gain range."""
