"""Griffe extension for the API reference: Sphinx roles in relnav's docstrings rendered as code.

The docstrings name other objects with Sphinx roles (``:func:`run_offline```, ``:class:`~relnav.io.Log```),
which Markdown would show verbatim.  Each role becomes a code span of the name it cites (``~`` keeps the last
component, as Sphinx does).  The docstrings in src/ stay as they are.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|data|attr|obj|exc|const):`(~?)([^`]+)`")


def _name(match: re.Match[str]) -> str:
    tilde, target = match.groups()
    target = target.strip()
    if tilde:
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


class SphinxRoles(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(_name, obj.docstring.value)
