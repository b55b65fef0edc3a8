"""The base of the project's own exceptions.

Every error a user can cause by bad input (a missing store, a corrupt checkpoint, an unknown preset, ...)
derives from :class:`DoughlabError`; the command line prints it as one line ``error: <message>`` and exits 2
(``--debug`` or ``DOUGHLAB_DEBUG=1`` shows the traceback). Each subclass also derives from the builtin
exception it replaced (``ValueError``, ``RuntimeError``), so ``except ValueError`` keeps working.
"""


class DoughlabError(Exception):
    """Base of doughlab's exceptions; the message names the problem (and the path or value at fault)."""


class UnknownNameError(DoughlabError, ValueError):
    """An unknown preset, policy kind, method or stage name."""


class FileFormatError(DoughlabError, ValueError):
    """A file that doughlab wrote cannot be read back (invalid JSON, ...)."""


class ArgumentRangeError(DoughlabError, ValueError):
    """A numeric argument outside its range (a benchmark's sizes and counts, ...)."""
