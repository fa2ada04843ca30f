"""Errors a user can cause.

Every error that bad input can trigger is a :class:`StiffbayesError` whose message
says *what* is wrong and *where* (file, row, column, argument). The CLI prints the
message on one line and exits with status 2, without a traceback.
"""

from __future__ import annotations

__all__ = [
    "StiffbayesError",
    "RobotDefinitionError",
    "ConfigurationError",
    "DataError",
    "UnreachableError",
    "SafetyError",
    "HardwareError",
]


class StiffbayesError(Exception):
    """Base class of every error a user can cause; the message is one line."""


class RobotDefinitionError(StiffbayesError):
    """A robot description (DH table, TOML file, URDF) is malformed."""


class ConfigurationError(StiffbayesError):
    """An argument or configuration value is invalid (wrong size, NaN, unknown name)."""


class DataError(StiffbayesError):
    """A measurement table or its sidecar fails validation."""


class UnreachableError(StiffbayesError):
    """A requested pose cannot be reached."""


class SafetyError(StiffbayesError):
    """A commanded motion was refused by the safety layer."""


class HardwareError(StiffbayesError):
    """A robot or sensor backend failed (connection lost, time-out, protective stop)."""
