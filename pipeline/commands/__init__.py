"""CLI commands that live in their own modules; each module exports ``command`` (a click command).

``pipeline.cli`` registers them by module name. Heavy imports stay inside the command bodies so that
``pipeline --help`` remains instant.
"""

COMMAND_MODULES: tuple[str, ...] = ("evaluate", "view", "synth", "demo", "sweep")
