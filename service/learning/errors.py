"""Exception hierarchy of the learning core: every refusal is a ``LearningError``."""

from __future__ import annotations


class LearningError(ValueError):
    """The learning core refuses its input; the message says which check failed and why."""


class DesignError(LearningError):
    """A waveform design (or table) is inconsistent: phases do not fit, range exceeded."""


class ConfigurationError(LearningError):
    """A learning configuration is invalid (gain outside 0 < γĉ < 2, bad basis size, ...)."""


class NonFiniteData(LearningError):
    """Trial data contain NaN or infinite values."""


class MalformedTrial(LearningError):
    """Trial arrays have the wrong shape, length or dtype."""


class TooFewDistinctAngles(LearningError):
    """Fewer distinct sample angles than basis functions: the fit is not unique."""


class IncompleteCycleCoverage(LearningError):
    """The trial does not cover a whole commutation cycle (0 → 2π)."""


class IllConditioned(LearningError):
    """The normal equations are rank deficient or too badly conditioned to solve."""


class StateMismatch(LearningError):
    """A learning state does not belong to this configuration, or is corrupt."""


class InvalidTimeColumn(MalformedTrial):
    """The time column is not strictly increasing or its sample rate is inconsistent."""


class NonMonotonicAngle(MalformedTrial):
    """α does not move monotonically in one direction (it reverses or stands still)."""


class ImplausibleTrial(LearningError):
    """The error is not plausible for the configured step size (e.g. a unit slip)."""


class TooFewSamples(LearningError):
    """Too few samples per parameter for an update whose noise the data can support."""
