"""Composition root: the `dexwild` command and its subcommands, config loading, wiring and logging.

Only this package knows about every other one (ui, recorder, uploader, trainer, devices); the
others never import it.
"""
