"""Test-suite setup.

This file's presence makes pytest (default ``prepend`` import mode) put ``tests/`` on ``sys.path`` before any test
module is collected, so tests share plain helpers with ``from helpers import ...`` (tests/helpers.py) instead of
importing one another.  Shared pytest fixtures go here."""

import pytest


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernel() -> None:
    """Compile (or load from the cache) the observer kernel once per test process, before any test runs.

    The commands print a one-time "compiling the observer kernel once" note on a cold cache; tests that assert what a
    command prints would otherwise depend on which of them happened to run first in a fresh checkout."""
    from relnav._jit import ensure_compiled

    ensure_compiled(report=None, offline=True, streaming=True)
