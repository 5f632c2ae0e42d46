"""Noise schedules, truncation and prediction parameterisations for map diffusion.

Schedules are modules with float64 buffers; :class:`Truncation` owns the training range and the
inference grid."""

from mapdiffusion.schedules.betas import BetaSchedule, make_betas
from mapdiffusion.schedules.noise_schedule import NoiseSchedule
from mapdiffusion.schedules.prediction import Prediction, from_x0, to_x0
from mapdiffusion.schedules.truncation import Truncation

__all__ = ["BetaSchedule", "NoiseSchedule", "Prediction", "Truncation", "from_x0", "make_betas", "to_x0"]
