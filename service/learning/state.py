"""Learning state: the iteration count, learned parameters θ_u and the robustness filter
they were learned with, with a JSON form."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.basis import parameter_names
from piezo_ilc.service.learning.config import LearningConfig
from piezo_ilc.service.learning.errors import StateMismatch

FloatArray = npt.NDArray[np.float64]

STATE_FORMAT = "piezo-ilc/learning-state"
STATE_VERSION = 2
# Version 1 predates the recorded filter: still read, as a state whose filter is unknown.
LEGACY_STATE_VERSION = 1
_KEYS = frozenset({"format", "version", "iteration", "basis", "theta_u"})
_FOURIER = re.compile(r"^fourier\((\d+)\)$")
_RBF = re.compile(r"^rbf\((\d+),([^)]+)\)$")


def family_size(description: str) -> int:
    """Parameter count of a family from its description (``fourier(100)`` → 200)."""
    if description in ("slope", "constant"):
        return 1
    if match := _FOURIER.match(description):
        return 2 * int(match.group(1))
    if match := _RBF.match(description):
        return int(match.group(1))
    raise StateMismatch(f"unknown basis family description {description!r}")


def _factors(value: object) -> tuple[float, ...]:
    """The ``forgetting`` list of a version-2 state (StateMismatch when malformed)."""
    if not (
        isinstance(value, list)
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
    ):
        raise StateMismatch("forgetting must be a list of numbers, one per parameter")
    return tuple(float(x) for x in value)


def _integer(value: object) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise StateMismatch(f"iteration must be an integer, got {value!r}")
    return value


@dataclass(frozen=True, eq=False)
class LearningState:
    """Learned correction after ``iteration`` updates: θ_u [V per basis unit] in the order
    of ``basis`` (family descriptions). ``theta_u`` is read-only.

    ``forgetting`` is the diagonal of the filter Q it was learned with, one factor per
    parameter in θ order (:meth:`LearningConfig.forgetting_factors`), or None when unknown
    (a version-1 state): a filter is part of what the state converges to, so a state is
    only continued under the filter it was learned with, as for the basis.
    """

    iteration: int
    theta_u: FloatArray
    basis: tuple[str, ...]
    forgetting: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        theta = np.array(self.theta_u, dtype=np.float64)
        if theta.ndim != 1:
            raise StateMismatch(f"theta_u must be 1-D, got shape {theta.shape}")
        if not np.all(np.isfinite(theta)):
            raise StateMismatch("theta_u contains NaN or infinite values")
        if (
            not isinstance(self.iteration, int)
            or isinstance(self.iteration, bool)
            or self.iteration < 0
        ):
            raise StateMismatch(f"iteration must be an integer >= 0, got {self.iteration!r}")
        basis = tuple(self.basis)
        expected = sum(family_size(d) for d in basis)
        if theta.shape[0] != expected:
            raise StateMismatch(
                f"theta_u has {theta.shape[0]} values but basis {list(basis)} has {expected}"
            )
        if self.forgetting is not None:
            factors = tuple(float(q) for q in self.forgetting)
            if len(factors) != theta.shape[0]:
                raise StateMismatch(
                    f"forgetting has {len(factors)} factors but theta_u has {theta.shape[0]}"
                )
            if not all(0.0 < q <= 1.0 for q in factors):  # also refuses NaN
                raise StateMismatch("forgetting factors must all be in (0, 1]")
            object.__setattr__(self, "forgetting", factors)
        theta.flags.writeable = False
        object.__setattr__(self, "theta_u", theta)
        object.__setattr__(self, "basis", basis)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LearningState):
            return NotImplemented
        return (
            self.iteration == other.iteration
            and self.basis == other.basis
            and self.forgetting == other.forgetting
            and np.array_equal(self.theta_u, other.theta_u)
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def theta(self) -> FloatArray:
        """Alias of ``theta_u``."""
        return self.theta_u

    def check_matches(self, config: LearningConfig) -> None:
        """Raise StateMismatch unless this state's basis, and its filter when recorded,
        are the configuration's (factors compared exactly: they round-trip JSON)."""
        families = config.basis_families()
        wanted = tuple(f.description for f in families)
        if self.basis != wanted:
            raise StateMismatch(
                f"state basis {list(self.basis)} does not match the configuration's "
                f"{list(wanted)}: start a new state or use the configuration it was learned with"
            )
        if self.forgetting is None:
            return
        configured = config.forgetting_factors()
        for name, learned, wanted_q in zip(
            parameter_names(families), self.forgetting, configured, strict=True
        ):
            if learned != wanted_q:
                raise StateMismatch(
                    f"state forgetting filter does not match the configuration's (first at "
                    f"{name}: q = {learned!r} learned, {float(wanted_q)!r} configured): "
                    "start a new state or use the configuration it was learned with"
                )

    def to_json(self) -> str:
        """JSON text; floats are written with round-trip precision. A state without a
        recorded filter is written as version 1, so it reads back as it was."""
        data: dict[str, Any] = {
            "format": STATE_FORMAT,
            "version": STATE_VERSION if self.forgetting is not None else LEGACY_STATE_VERSION,
            "iteration": self.iteration,
            "basis": list(self.basis),
            "theta_u": [float(x) for x in self.theta_u],
        }
        if self.forgetting is not None:
            data["forgetting"] = list(self.forgetting)
        return json.dumps(data, indent=1)

    @classmethod
    def from_json(cls, text: str, config: LearningConfig | None = None) -> LearningState:
        """Parse and validate; with ``config``, also refuse a state of another basis or
        (version 2) another forgetting filter."""
        try:
            data: Any = json.loads(text)
        except (json.JSONDecodeError, TypeError, RecursionError, ValueError) as exc:
            what = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
            raise StateMismatch(f"learning state is not valid JSON: {what}") from None
        if not isinstance(data, dict):
            raise StateMismatch("learning state must be a JSON object")
        version = data.get("version")
        if data.get("format") == STATE_FORMAT and data.get("model") == "rate-aware":
            raise StateMismatch(
                f"this is a rate-aware learning state (version {version!r}, one table per "
                "step frequency): read it with RateAwareState.from_json, not as a "
                "single-table state"
            )
        if (
            data.get("format") != STATE_FORMAT
            or isinstance(version, bool)
            or version not in (LEGACY_STATE_VERSION, STATE_VERSION)
        ):
            raise StateMismatch(
                f"not a learning state of format {STATE_FORMAT!r} version "
                f"{LEGACY_STATE_VERSION} or {STATE_VERSION}"
            )
        keys = _KEYS | {"forgetting"} if version == STATE_VERSION else _KEYS
        extra = set(data) - keys
        if extra:
            raise StateMismatch(f"unknown keys in learning state: {sorted(extra)}")
        forgetting: tuple[float, ...] | None = None
        if version == STATE_VERSION:
            if "forgetting" not in data:
                raise StateMismatch(f"a version {STATE_VERSION} state needs 'forgetting'")
            forgetting = _factors(data["forgetting"])
        basis, theta = data.get("basis"), data.get("theta_u")
        if not (isinstance(basis, list) and all(isinstance(d, str) for d in basis)):
            raise StateMismatch("basis must be a list of family descriptions")
        if not (
            isinstance(theta, list)
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in theta)
            and all(math.isfinite(x) for x in theta)
        ):
            raise StateMismatch("theta_u must be a list of finite numbers")
        state = cls(
            iteration=_integer(data.get("iteration")),
            theta_u=np.asarray(theta, float),
            basis=tuple(basis),
            forgetting=forgetting,
        )
        if config is not None:
            state.check_matches(config)
        return state
