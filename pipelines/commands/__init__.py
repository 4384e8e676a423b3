"""Subcommands of the `pointweave` CLI, one module each."""
