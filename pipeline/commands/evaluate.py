"""Placeholder for the `evaluate` command (being written)."""

import click

from pipeline.errors import PipelineError


@click.command("eval")
def command() -> None:
    """(not yet available)"""
    raise PipelineError("not yet implemented")
