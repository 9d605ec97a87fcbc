"""The command-line shells over :mod:`verify`: ``coils-verify`` and ``python -m verify.report``."""
