"""Closed-loop approach and landing on a moving deck with a relative-state estimator in the loop.

Layers: :mod:`.vehicle` (multirotor rigid body with an autopilot's inner loops), :mod:`.attitude` (the onboard
attitude filter on the UAV's own IMU), :mod:`.deck` (deck motion and the platform IMU), :mod:`.scenarios`
(built-in ``ship-ss4``, ``truck``, ``rover-turning`` and TOML files), :mod:`.guidance` (approach, track, descend,
wave off), :mod:`.estimators` (relnav observers, EKF, truth behind one small interface), :mod:`.lte` (the
PX4-structure landing target estimator, today's practice), :mod:`.loop` (one
landing, sensors in the loop), :mod:`.montecarlo` (seeded runs over processes, ``summary.json``) and
:mod:`.plot` (figures, animation).  ``relnav land`` is :mod:`.command`.

Importing this package is cheap: the submodules are loaded on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "VehicleParams": "vehicle",
    "VehicleState": "vehicle",
    "AttitudeFilter": "attitude",
    "AttitudeFilterParams": "attitude",
    "DeckMotion": "deck",
    "DeckTrajectory": "deck",
    "LandingScenario": "scenarios",
    "get_scenario": "scenarios",
    "BUILTIN": "scenarios",
    "GuidanceParams": "guidance",
    "Controller": "guidance",
    "run_landing": "loop",
    "LandingResult": "loop",
    "run_campaign": "montecarlo",
    "CampaignResult": "montecarlo",
    "clopper_pearson": "montecarlo",
    "LTEEstimator": "lte",
    "LTEParams": "lte",
    "Maneuver": "deck",
    "bank_deck": "scenarios",
    "bank_deck_toml": "scenarios",
}


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'relnav.landing' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


__all__ = sorted(_EXPORTS)
