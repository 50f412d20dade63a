"""Errors a user can act on. Commands print them as one line (no traceback unless --debug)."""

from __future__ import annotations


class RgDaggerError(Exception):
    """Base class: a problem with the user's input, config, files or environment."""


class ConfigError(RgDaggerError, ValueError):
    """A config file or override is malformed, has an unknown key or a value out of range."""


class LogError(RgDaggerError):
    """An MCAP log is missing, damaged, of another tool, or of an unsupported schema version."""


class CheckpointError(RgDaggerError):
    """A checkpoint is missing, unsafe (pickled) or does not match the model."""


class DataError(RgDaggerError):
    """A training set or a selection is empty or inconsistent."""


class OutputError(RgDaggerError, OSError):
    """An output cannot be written: no space left, a read-only file system, a folder or a file
    in the way. The message names the output (and the space free where it matters)."""


class PolicyError(RgDaggerError):
    """An outside policy (``--policy MODULE:FACTORY``) cannot be imported or made, or its
    ``predict`` breaks the protocol (not one finite steering in [-1, 1])."""
