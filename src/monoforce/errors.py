"""Errors raised by monoforce.

Every check on user input raises one of these, with a message that names the
offending argument, its expected and actual shape/value, and what to do.
All derive from :class:`MonoforceError`; most also derive from the matching
builtin (``ValueError``) so generic handlers keep working.
"""


class MonoforceError(Exception):
    """Base class of all monoforce errors."""


class ShapeError(MonoforceError, ValueError):
    """A tensor or array has the wrong shape or dtype."""


class NonFiniteError(MonoforceError, ValueError):
    """An input contains NaN or infinity."""


class UnstableTimeStepError(MonoforceError, ValueError):
    """The integration step is too large for the contact stiffness/damping."""


class CalibrationError(MonoforceError, ValueError):
    """Camera or sensor calibration is missing or malformed."""


class DataFormatError(MonoforceError, ValueError):
    """A dataset file or folder is missing, truncated or inconsistent."""


class ConfigError(MonoforceError, ValueError):
    """A configuration file or option is invalid."""
