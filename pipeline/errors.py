"""The one error type the CLI turns into a clean message (exit code 2) instead of a traceback.

Raise a subclass with a message that names the file, key or value at fault.
"""


class CitrusmapError(ValueError):
    """Bad input or state that the user can fix; the message says what and where."""
