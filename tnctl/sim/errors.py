"""The one exception type for bad user input: the CLI prints its message as one line."""


class ConfigError(ValueError):
    """Bad input (file, element, value, option); the message names the problem and valid choices."""
