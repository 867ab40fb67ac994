"""The error every configuration problem raises."""


class ConfigError(ValueError):
    """A bad configuration: the message names the key, where it came from and what was expected."""
