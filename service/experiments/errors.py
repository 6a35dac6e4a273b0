"""Exceptions of the experiments package: one hierarchy, subclassing builtins where apt."""

from __future__ import annotations


class ExperimentError(Exception):
    """Base of every error raised by ``service.experiments``."""


class UnknownExperiment(ExperimentError, LookupError):
    """No experiment is registered under the requested name."""

    def __init__(self, name: str, known: list[str]) -> None:
        super().__init__(f"unknown experiment {name!r}; known: {', '.join(known)}")
        self.name = name
        self.known = known


class TrialDataError(ExperimentError, ValueError):
    """Trial samples that cannot be used (shape mismatch, NaN, too few samples)."""


class MethodConfigError(ExperimentError, ValueError):
    """A compensation method was configured with values it cannot work with."""
