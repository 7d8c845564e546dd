"""Placeholder for the `demo` command (being written)."""

import click

from pipeline.errors import PipelineError


@click.command("demo")
def command() -> None:
    """(not yet available)"""
    raise PipelineError("not yet implemented")
