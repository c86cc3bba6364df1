"""Baseline estimators the observers are compared with (docs/baseline.md)."""

from .ekf import EKF, EKFHistory, EKFParams, EKFState, fuse_vision, initial_state, propagate, run_ekf_offline, step

__all__ = [
    "EKF",
    "EKFHistory",
    "EKFParams",
    "EKFState",
    "fuse_vision",
    "initial_state",
    "propagate",
    "run_ekf_offline",
    "step",
]
