"""The errors bad input gets: a message that names the bad value and says what is allowed.

The command-line apps print these as one line and exit with status 2; anything else is a bug and
keeps its traceback.
"""


class BadInput(ValueError):
    """A parameter, file or state that cannot be used."""


class PluginError(BadInput, ImportError):
    """A scenario plugin that cannot be loaded."""
