"""Exceptions that carry a one-line message meant for the user."""


class UserError(Exception):
    """Bad input or configuration: the CLI prints the message on one line and exits nonzero."""


class ScanError(UserError):
    """A single scan cannot be used (empty, too few points, missing fields, bad stamp)."""
