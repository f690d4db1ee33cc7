"""The error a user can fix by changing a flag, a path or an input.

Every ``attclf`` subcommand prints a :class:`UserError` as one line on stderr and exits with
code 2; library callers catch it like any other exception. Domain errors that are the
user's to fix (a bad dataset, a checkpoint that does not match, an infeasible suite) derive
from it.
"""

from __future__ import annotations


class UserError(Exception):
    """An error caused by the user's input (flags, paths, files); shown as one line."""
