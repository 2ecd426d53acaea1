"""The error a user can cause, in one place (io, limits and the rest raise it)."""


class ScanError(ValueError):
    """A scan that cannot be rigged; the message is meant for the user."""
