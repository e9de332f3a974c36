"""Lightning callbacks of the project."""

from uloc.callbacks.timing import EpochTimer

__all__ = ["EpochTimer"]
