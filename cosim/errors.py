"""The one exception type for a user's mistake.

Anything a user can get wrong (a file, a key, a value, an option) raises :class:`UserError`
with a message naming *where* (file, entry or key) and *what was expected*.  The CLI prints that
message on stderr and exits with status 2; it never shows a traceback for a ``UserError``.
"""


class UserError(Exception):
    """Bad input from the user: the message says what was wrong and where."""

    exit_code = 2
