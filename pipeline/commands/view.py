"""Placeholder for the `view` command (being written)."""

import click

from pipeline.errors import PipelineError


@click.command("view")
def command() -> None:
    """(not yet available)"""
    raise PipelineError("not yet implemented")
