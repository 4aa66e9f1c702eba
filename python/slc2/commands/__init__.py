"""One module per ``slc2`` subcommand, each with ``register(subparsers)``; see :mod:`slc2.cli`."""


class CLIError(Exception):
    """An error meant for the user: printed as one line (naming the file or option), exit status 2."""
