"""One module per ``slc2`` subcommand, each with ``register(subparsers)``; see :mod:`slc2.cli`."""
