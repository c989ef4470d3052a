"""The one error type for bad configuration or bad job input; jobs turn it into exit code 2.

A leaf module (it imports nothing of the project), so every layer may raise it: the file systems
and data readers below the config schemas as much as the job contract above them.
"""


class ConfigError(ValueError):
    """A configuration or input problem the user can fix; the message names the key or record."""
