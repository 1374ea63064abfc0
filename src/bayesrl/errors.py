"""The exceptions that every layer of the library may raise and the command line reports."""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad configuration key or value; the message names the key and what is allowed."""


__all__ = ["ConfigError"]
