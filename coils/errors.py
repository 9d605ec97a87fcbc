"""The error the command-line tools report in one line with exit code 2 (see :mod:`coils.commandline`)."""


class InputError(Exception):
    """Bad user input: a missing or corrupt file, wrong dimensions, an unknown name."""
