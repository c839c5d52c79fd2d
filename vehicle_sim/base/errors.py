"""Errors that user input can cause: reported as one line, exit code 2, never a traceback."""


class ConfigError(ValueError):
    """A scenario, gain set or command-line value that cannot be used."""
