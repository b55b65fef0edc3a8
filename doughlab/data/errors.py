"""Errors of the data layer."""

from doughlab.errors import DoughlabError


class DatasetError(DoughlabError, RuntimeError):
    """A demonstration store is missing, corrupt, locked, or from another format version.

    The message always names the store's path and the problem.
    """
