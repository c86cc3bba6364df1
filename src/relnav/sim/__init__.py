"""Simulation: trajectories (:mod:`.trajectory`), sensors (:mod:`.sensors`), named and TOML scenarios
(:mod:`.scenarios`) and the random scenario bank (:mod:`.bank`).

The bank's names load on first use: ``relnav.sim.random_scenario(seed)``, ``scenario_to_toml``, ``save_toml``,
``without_biases``, ``DEV_SEEDS``, ``TEST_SEED0``.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> module of this package that defines it (imported on first access)
_LAZY = {
    "random_scenario": "bank",
    "without_biases": "bank",
    "check_seed": "bank",
    "seed_split": "bank",
    "DEV_SEEDS": "bank",
    "TEST_SEED0": "bank",
    "BANK_VERSION": "bank",
    "scenario_to_toml": "scenarios",
    "save_toml": "scenarios",
    "load_toml": "scenarios",
    "Scenario": "scenarios",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'relnav.sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = sorted(_LAZY)
