"""The errors of the server package: one base class, so that a caller can tell the server's own
refusals and failures from any other exception (a stray `KeyError` must never become a 404)."""

from __future__ import annotations


class ServerError(Exception):
    """Base class of every error raised by `server`."""
