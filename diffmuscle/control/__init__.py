"""Controllers for the muscle-load system (Veltink et al. 1992, eqs. 9-15, Fig. 5):
the nonlinear compensator, the PID, their combination, the closed loop, the
paper's tuning rule and robust tuning through the differentiable closed loop."""

from ._checks import ReferenceRangeWarning as ReferenceRangeWarning
from .build import BuiltController as BuiltController
from .build import build_controller as build_controller
from .build import build_controller_with_tuning as build_controller_with_tuning
from .closed_loop import ClosedLoopScore as ClosedLoopScore
from .closed_loop import ClosedLoopTrial as ClosedLoopTrial
from .closed_loop import batch_closed_loop as batch_closed_loop
from .closed_loop import closed_loop as closed_loop
from .closed_loop import closed_loop_score as closed_loop_score
from .compensator import SATURATION_TOL as SATURATION_TOL
from .compensator import CompensatorOutput as CompensatorOutput
from .compensator import compensate as compensate
from .controllers import PID as PID
from .controllers import AbstractController as AbstractController
from .controllers import AbstractFeedback as AbstractFeedback
from .controllers import Combined as Combined
from .controllers import Compensator as Compensator
from .controllers import Scheduled as Scheduled
from .controllers import scheduled as scheduled
from .pid import PIDGains as PIDGains
from .pid import pid_zeros as pid_zeros
from .reference import paper_reference as paper_reference
from .reference import step_reference as step_reference
from .score import RUNAWAY_RMS_DEG as RUNAWAY_RMS_DEG
from .score import ran_away as ran_away
from .score import rms_deg as rms_deg
from .tuning import TuneResult as TuneResult
from .tuning import TuningWarning as TuningWarning
from .tuning import step_overshoot as step_overshoot
from .tuning import tune as tune
from .tuning import tune_K as tune_K
