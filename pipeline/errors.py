"""The one error type the CLI turns into a one-line message (no traceback)."""


class PipelineError(Exception):
    """Bad input or a refused action; the message names the file, frame, channel or parameter."""
