"""Placeholder for the `synth` command (being written)."""

import click

from pipeline.errors import PipelineError


@click.command("synth")
def command() -> None:
    """(not yet available)"""
    raise PipelineError("not yet implemented")
