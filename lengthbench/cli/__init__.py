"""cli: the ``lengthbench`` command, one module per subcommand; parses strings once into typed config."""

from lengthbench.cli.main import main

__all__ = ["main"]
