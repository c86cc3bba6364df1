"""mkdocs hook: the CLI reference page, generated from relnav's argparse parser at build time.

``relnav.cli.build_parser()`` is the single source of every option and help text, so the page
``reference/cli.md`` is rendered from it on each build (never copied by hand): the top-level help, then
each subcommand's ``format_help()``.  The page is added to the build in memory; nothing is written to docs/.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files

PAGE = "reference/cli.md"
#: help is wrapped to this width whatever the terminal that runs the build, so the page is reproducible
WIDTH = "100"

INTRO = """\
# Command-line reference

This page is generated from `relnav.cli.build_parser()` when the site is built: it is the text that
`relnav COMMAND --help` prints. The workflows that use these commands are in *Getting started*; file formats
and columns in [Files](../io.md), log maps in [Flight logs](../logs.md).

Conventions shared by every command:

* Values starting with `-` need `=`: `--xi0=-1,2,3`.
* The format of every file follows its extension (`.csv`, `.csv.gz`, `.parquet`, `.npz`; `.mcap` output for
  Foxglove); any other output name is an error.
* Outputs are written atomically: a failed or interrupted run leaves a previous file as it was.
* Bad input prints one line `relnav: error: ...` (at most 200 characters) and exits with status 2; an internal
  error (a bug) prints `relnav: internal error: ...` and exits with status 1.
"""


@contextmanager
def _columns(width: str) -> Iterator[None]:
    """argparse wraps help to $COLUMNS; fix it for the duration of the rendering."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = width
    try:
        yield
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:  # argparse has no public accessor for the subcommands
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _fence(text: str) -> str:
    return f"```text\n{text.rstrip()}\n```\n"


def render() -> str:
    if importlib.util.find_spec("relnav") is None:  # built from a checkout without installing relnav
        sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "src"))
    from relnav.cli import build_parser

    with _columns(WIDTH):
        parser = build_parser()
        parts = [INTRO, "## `relnav`\n", _fence(parser.format_help())]
        for name, sub in _subparsers(parser).items():
            parts += [f"## `relnav {name}`\n", _fence(sub.format_help())]
    return "\n".join(parts)


def on_files(files: Files, config: MkDocsConfig) -> Files:
    files.append(File.generated(config, PAGE, content=render()))
    return files
