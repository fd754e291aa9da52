"""The errors of the storage package: one base class, so that a caller can catch everything
storage refuses (`except StorageError`) or one kind of refusal by its own class."""

from __future__ import annotations


class StorageError(Exception):
    """Base class of every error raised by `storage`."""
