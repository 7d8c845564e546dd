"""The framework: recordings, the stage contract and runner, configs, provenance and the CLI.

It knows nothing about navigation cells; those live in ``stages``.
"""
