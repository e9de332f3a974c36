"""Lightning callbacks of the project."""

from uloc.callbacks.ema import EMA
from uloc.callbacks.fault import FaultInjection
from uloc.callbacks.lr import StepLR
from uloc.callbacks.timing import EpochTimer

__all__ = ["EMA", "EpochTimer", "FaultInjection", "StepLR"]
