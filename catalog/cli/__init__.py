"""The ``dus`` command line: thin click commands over each stage's Python API.

One module per group of stages: :mod:`.tiles` (fetch, serve, patches),
:mod:`.models` (train, evaluate, classify, sweep), :mod:`.positions` (index, locate,
evaluate-retrieval), :mod:`.pipeline` (catalog, build, demo), :mod:`.flights` (fly, track),
:mod:`.maps` (view); :mod:`.options` holds :func:`~.options.run_cli` and every shared option. Commands import the libraries they
call when they run, so ``dus --help`` and the tile commands start without PyTorch.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import click

from . import flights, maps, models, pipeline, positions, tiles
from .options import run_cli


@click.group("dus")
@click.version_option(package_name="deep-urban-signatures")
def dus() -> None:
    """Deep Urban Signatures: localize a drone against on-board satellite maps."""


for _module in (pipeline, tiles, models, positions, flights, maps):
    for _cmd in _module.COMMANDS:
        dus.add_command(_cmd)


def main(args: Sequence[str] | None = None) -> None:
    """The ``dus`` console script."""
    sys.exit(run_cli(dus, args, prog_name="dus"))


__all__ = ["dus", "main", "run_cli"]
