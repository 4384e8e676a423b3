"""The ``pointweave`` command: argument parsing only, one module per subcommand.

Each ``pipelines/cli/<name>.py`` provides ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``
and calls the rooms (:mod:`pipelines.render`, :mod:`pipelines.training`, :mod:`pipelines.evaluation`,
:mod:`pipelines.viewer`) for the work. ``python -m pipelines.cli`` and the ``pointweave`` console
script both run :func:`pipelines.cli.entry.main`.
"""

from pipelines.cli.entry import COMMANDS, build_parser, main

__all__ = ["COMMANDS", "build_parser", "main"]
