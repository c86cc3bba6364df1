"""Observers: pure step functions (:mod:`.core`), offline driver (:mod:`.offline`), streaming classes."""

from .core import ImuSample, ObserverState, fuse_vision, initial_state, propagate, step
from .offline import History, run_offline
from .params import ObserverParams
from .streaming import CascadeObserver, CoupledObserver, Estimate, FusionStatus, ObserverStatus, StreamingObserver

__all__ = [
    "CascadeObserver",
    "CoupledObserver",
    "Estimate",
    "FusionStatus",
    "History",
    "ImuSample",
    "ObserverParams",
    "ObserverState",
    "ObserverStatus",
    "StreamingObserver",
    "fuse_vision",
    "initial_state",
    "propagate",
    "run_offline",
    "step",
]
