"""The rate-aware model: a full θ per knot frequency, per walking direction, and its JSON.

The correction the board runs at step frequency f is the blend of the tables of the two
knots of f's direction around |f| (``knots.knot_weights``), i.e. θ(f) is piecewise linear
in ln|f| between knots and constant beyond the outermost ones. Forward (f > 0) and
backward (f < 0) have knots of their own: the disturbances differ with the direction
(touch-down happens at the other end of a contact window, hysteresis runs the other
branch). A direction without knots runs the other direction's knots at |f| when
``mirror_direction`` is set (docs/learning.md has the measurement), else the nominal
tables.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.learning.basis import BasisFamily, ConstantBasis, parameter_names
from piezo_ilc.service.learning.config import LearningConfig
from piezo_ilc.service.learning.errors import ConfigurationError, StateMismatch
from piezo_ilc.service.learning.placement import MAX_KNOT_HZ, MIN_KNOT_HZ
from piezo_ilc.service.learning.state import STATE_FORMAT, LearningState, family_size

FloatArray = npt.NDArray[np.float64]

RATE_AWARE_VERSION = 3  # versions 1 and 2 are the single-table states (LearningState)
RATE_AWARE_MODEL = "rate-aware"
MAX_STATE_CHARACTERS = 64 << 20  # 2 directions × 64 knots × 4096 parameters fit easily
MAX_KNOTS_LIMIT = 64
DEFAULT_KNOT_TOLERANCE = 0.05
DEFAULT_KNOT_SPACING = 2.0
DEFAULT_MAX_KNOTS = 16
_STATE_KEYS = frozenset({"format", "version", "model", "iteration", "basis", "forgetting", "knots"})
_KNOT_KEYS = frozenset({"frequency_hz", "updates", "theta_u"})


class SingleTableState(StateMismatch):
    """A learning state of the single-table kind (format versions 1 and 2)."""


@dataclass(frozen=True)
class RateAwareConfig:
    """The learning configuration plus how knots are placed.

    ``knot_tolerance``: step frequencies within this relative distance share a knot (a
    trial at 10.3 Hz updates the 10 Hz knot); ``knot_spacing``: a ramp trial places knots
    at most this ratio apart; ``max_knots``: per direction; ``mirror_direction``: a
    direction without knots runs the other direction's.
    """

    learning: LearningConfig = field(default_factory=LearningConfig)
    knot_tolerance: float = DEFAULT_KNOT_TOLERANCE
    knot_spacing: float = DEFAULT_KNOT_SPACING
    max_knots: int = DEFAULT_MAX_KNOTS
    mirror_direction: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.learning, LearningConfig):
            raise ConfigurationError(f"learning must be a LearningConfig, got {self.learning!r}")
        tolerance, spacing = self.knot_tolerance, self.knot_spacing
        if not (isinstance(tolerance, int | float) and 0.0 < tolerance <= 0.25):
            raise ConfigurationError(f"knot_tolerance must be in (0, 0.25], got {tolerance!r}")
        if not (
            isinstance(spacing, int | float)
            and math.isfinite(spacing)
            and (1.0 + tolerance) ** 2 < spacing <= 100.0
        ):
            raise ConfigurationError(
                f"knot_spacing must be a ratio above (1 + knot_tolerance)^2 = "
                f"{(1.0 + tolerance) ** 2:.4g} and at most 100, got {spacing!r}"
            )
        if (
            isinstance(self.max_knots, bool)
            or not isinstance(self.max_knots, int)
            or not 1 <= self.max_knots <= MAX_KNOTS_LIMIT
        ):
            raise ConfigurationError(
                f"max_knots must be an integer in 1…{MAX_KNOTS_LIMIT}, got {self.max_knots!r}"
            )
        if not isinstance(self.mirror_direction, bool):
            raise ConfigurationError("mirror_direction must be true or false")

    @property
    def log_tolerance(self) -> float:
        return math.log1p(self.knot_tolerance)

    @property
    def log_spacing(self) -> float:
        return math.log(self.knot_spacing)

    def knot_families(self) -> list[BasisFamily]:
        """The families a knot holds: every applied family of the configuration (the
        constant, a position offset, is estimated per trial and never stored)."""
        return [f for f in self.learning.basis_families() if not isinstance(f, ConstantBasis)]

    def knot_forgetting(self) -> FloatArray:
        """The Q filter of a knot's parameters (the configuration's, without the constant)."""
        factors = self.learning.forgetting_factors()
        keep = np.concatenate(
            [
                np.full(f.size, not isinstance(f, ConstantBasis), dtype=bool)
                for f in self.learning.basis_families()
            ]
        )
        result: FloatArray = factors[keep]
        return result


@dataclass(frozen=True, eq=False)
class Knot:
    """One knot: its step frequency (negative: walking backwards), the learned θ_u of its
    tables [V per basis unit] and how many trials updated it."""

    frequency_hz: float
    theta_u: FloatArray
    updates: int = 0

    def __post_init__(self) -> None:
        f = self.frequency_hz
        if isinstance(f, bool) or not isinstance(f, int | float) or not math.isfinite(f):
            raise StateMismatch(f"knot frequency must be a finite number, got {f!r}")
        if not MIN_KNOT_HZ <= abs(f) <= MAX_KNOT_HZ:
            raise StateMismatch(
                f"knot frequency {f!r} Hz is outside ±{MIN_KNOT_HZ:g}…{MAX_KNOT_HZ:g} Hz"
            )
        theta = np.array(self.theta_u, dtype=np.float64)
        if theta.ndim != 1 or not np.all(np.isfinite(theta)):
            raise StateMismatch("a knot's theta_u must be a 1-D list of finite numbers")
        if isinstance(self.updates, bool) or not isinstance(self.updates, int) or self.updates < 0:
            raise StateMismatch(f"a knot's updates must be an integer >= 0, got {self.updates!r}")
        theta.flags.writeable = False
        object.__setattr__(self, "frequency_hz", float(f))
        object.__setattr__(self, "theta_u", theta)

    @property
    def direction(self) -> int:
        return 1 if self.frequency_hz > 0.0 else -1

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Knot):
            return NotImplemented
        return (
            self.frequency_hz == other.frequency_hz
            and self.updates == other.updates
            and np.array_equal(self.theta_u, other.theta_u)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class RateAwareState:
    """Learned knots after ``iteration`` updates; ``basis`` and ``forgetting`` describe a
    knot's parameters (applied families, Q factors), as for the single-table state."""

    iteration: int
    basis: tuple[str, ...]
    forgetting: tuple[float, ...]
    knots: tuple[Knot, ...] = ()

    def __post_init__(self) -> None:
        if (
            isinstance(self.iteration, bool)
            or not isinstance(self.iteration, int)
            or self.iteration < 0
        ):
            raise StateMismatch(f"iteration must be an integer >= 0, got {self.iteration!r}")
        basis = tuple(self.basis)
        size = sum(family_size(d) for d in basis)
        forgetting = tuple(float(q) for q in self.forgetting)
        if len(forgetting) != size:
            raise StateMismatch(f"forgetting has {len(forgetting)} factors for {size} parameters")
        if not all(0.0 < q <= 1.0 for q in forgetting):  # also refuses NaN
            raise StateMismatch("forgetting factors must all be in (0, 1]")
        knots = tuple(sorted(self.knots, key=lambda k: k.frequency_hz))
        for knot in knots:
            if knot.theta_u.shape[0] != size:
                raise StateMismatch(
                    f"knot at {knot.frequency_hz:g} Hz has {knot.theta_u.shape[0]} parameters, "
                    f"basis {list(basis)} has {size}"
                )
        frequencies = [k.frequency_hz for k in knots]
        if len(set(frequencies)) != len(frequencies):
            raise StateMismatch("two knots at the same step frequency")
        object.__setattr__(self, "basis", basis)
        object.__setattr__(self, "forgetting", forgetting)
        object.__setattr__(self, "knots", knots)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RateAwareState):
            return NotImplemented
        return (
            self.iteration == other.iteration
            and self.basis == other.basis
            and self.forgetting == other.forgetting
            and self.knots == other.knots
        )

    __hash__ = None  # type: ignore[assignment]

    def direction_knots(self, direction: int) -> tuple[Knot, ...]:
        """Knots of one direction (+1/−1), |f| ascending."""
        chosen = [k for k in self.knots if k.direction == (1 if direction > 0 else -1)]
        return tuple(sorted(chosen, key=lambda k: abs(k.frequency_hz)))

    def check_matches(self, config: RateAwareConfig) -> None:
        """Raise StateMismatch unless the knots' basis and filter are the configuration's
        and no direction holds more knots than it allows."""
        families = config.knot_families()
        wanted = tuple(f.description for f in families)
        if self.basis != wanted:
            raise StateMismatch(
                f"state basis {list(self.basis)} does not match the configuration's "
                f"{list(wanted)}: start a new state or use the configuration it was learned with"
            )
        for name, learned, configured in zip(
            parameter_names(families), self.forgetting, config.knot_forgetting(), strict=True
        ):
            if learned != configured:
                raise StateMismatch(
                    f"state forgetting filter does not match the configuration's (first at "
                    f"{name}: q = {learned!r} learned, {float(configured)!r} configured): "
                    "start a new state or use the configuration it was learned with"
                )
        for direction in (1, -1):
            count = len(self.direction_knots(direction))
            if count > config.max_knots:
                raise StateMismatch(
                    f"state holds {count} knots in one direction, the configuration allows "
                    f"{config.max_knots} (max_knots)"
                )

    def to_json(self) -> str:
        """JSON text; floats are written with round-trip precision."""
        data: dict[str, Any] = {
            "format": STATE_FORMAT,
            "version": RATE_AWARE_VERSION,
            "model": RATE_AWARE_MODEL,
            "iteration": self.iteration,
            "basis": list(self.basis),
            "forgetting": list(self.forgetting),
            "knots": [
                {
                    "frequency_hz": k.frequency_hz,
                    "updates": k.updates,
                    "theta_u": [float(x) for x in k.theta_u],
                }
                for k in self.knots
            ],
        }
        return json.dumps(data, indent=1)

    @classmethod
    def from_json(cls, text: str, config: RateAwareConfig | None = None) -> RateAwareState:
        """Parse and validate; with ``config``, also refuse a state of another basis or
        filter. A single-table state (versions 1, 2) is refused as ``SingleTableState``."""
        if not isinstance(text, str):
            raise StateMismatch("a learning state is JSON text")
        if len(text) > MAX_STATE_CHARACTERS:
            raise StateMismatch(
                f"learning state is {len(text)} characters; a state is at most "
                f"{MAX_STATE_CHARACTERS} (is it the right file?)"
            )
        try:
            data: Any = json.loads(text)
        except (json.JSONDecodeError, RecursionError, ValueError) as exc:
            what = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
            raise StateMismatch(f"learning state is not valid JSON: {what}") from None
        if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
            raise StateMismatch(f"not a learning state (format {STATE_FORMAT!r} expected)")
        version = data.get("version")
        if version in (1, 2) and not isinstance(version, bool):
            raise SingleTableState(
                f"this is a single-table learning state (version {version}: one table for "
                "every step frequency); the rate-aware learner keeps one table per step "
                "frequency. Start a new state, or convert it to one knot at the step "
                "frequency it was learned at (migrate_single_table, `piezo-ilc learn "
                "--from-single-table F_HZ`)"
            )
        if version != RATE_AWARE_VERSION or isinstance(version, bool):
            raise StateMismatch(
                f"learning state version {version!r} is unknown (this learner reads "
                f"version {RATE_AWARE_VERSION}, {RATE_AWARE_MODEL!r})"
            )
        extra = set(data) - _STATE_KEYS
        if extra:
            raise StateMismatch(f"unknown keys in learning state: {sorted(extra)}")
        if data.get("model") != RATE_AWARE_MODEL:
            raise StateMismatch(f"model must be {RATE_AWARE_MODEL!r}, got {data.get('model')!r}")
        basis = data.get("basis")
        if not (isinstance(basis, list) and all(isinstance(d, str) for d in basis)):
            raise StateMismatch("basis must be a list of family descriptions")
        knots_data = data.get("knots")
        if not isinstance(knots_data, list):
            raise StateMismatch("knots must be a list")
        state = cls(
            iteration=_integer(data.get("iteration"), "iteration"),
            basis=tuple(basis),
            forgetting=_numbers(data.get("forgetting"), "forgetting"),
            knots=tuple(_knot(k) for k in knots_data),
        )
        if config is not None:
            state.check_matches(config)
        return state


def _integer(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise StateMismatch(f"{what} must be an integer, got {value!r}")
    return value


def _numbers(value: object, what: str) -> tuple[float, ...]:
    if not (
        isinstance(value, list)
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
        and all(math.isfinite(x) for x in value)
    ):
        raise StateMismatch(f"{what} must be a list of finite numbers")
    return tuple(float(x) for x in value)


def _knot(value: object) -> Knot:
    if not isinstance(value, dict):
        raise StateMismatch("every knot must be an object")
    extra = set(value) - _KNOT_KEYS
    if extra:
        raise StateMismatch(f"unknown keys in a knot: {sorted(extra)}")
    frequency = value.get("frequency_hz")
    if isinstance(frequency, bool) or not isinstance(frequency, int | float):
        raise StateMismatch(f"knot frequency_hz must be a number, got {frequency!r}")
    return Knot(
        frequency_hz=float(frequency),
        theta_u=np.asarray(_numbers(value.get("theta_u"), "a knot's theta_u"), dtype=np.float64),
        updates=_integer(value.get("updates"), "a knot's updates"),
    )


def migrate_single_table(
    state: LearningState, frequency_hz: float, config: RateAwareConfig
) -> RateAwareState:
    """A rate-aware state with one knot at ``frequency_hz`` holding a single-table θ.

    With one knot the model is that table at every step frequency, exactly what ran
    before; later trials at other frequencies add knots starting from it. The single-table
    state must have the configuration's basis (its constant is dropped: never applied).
    """
    state.check_matches(config.learning)
    families = config.learning.basis_families()
    keep = np.concatenate(
        [np.full(f.size, not isinstance(f, ConstantBasis), dtype=bool) for f in families]
    )
    return RateAwareState(
        iteration=0,
        basis=tuple(f.description for f in config.knot_families()),
        forgetting=tuple(float(q) for q in config.knot_forgetting()),
        knots=(Knot(float(frequency_hz), np.asarray(state.theta_u)[keep], 0),),
    )
