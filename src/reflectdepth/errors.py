"""Exceptions for problems the user can fix (bad files, bad arguments).

The CLI turns a :class:`UserError` into one line on stderr and a non-zero exit; library
code raises it (never ``assert``) when an input is unusable, naming the file or argument.
"""


class UserError(Exception):
    """An input problem the user can fix; the message names the file or argument."""
