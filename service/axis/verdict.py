"""The verdict on a finished trial: refuse, learn or revert, with the reason. Pure.

``screen`` decides before learning whether the data can be learned from at all;
``judge`` combines that, the learning core's answer and the divergence guard's into one
``Verdict``, which the books commit once (``service.axis.books``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezo_ilc.service.axis.divergence import Divergence
from piezo_ilc.service.learning import RateAwareState
from piezo_ilc.service.ledger import TrialVerdict

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class TrialLimits:
    """What a trial must satisfy to be learned from (from the actuator's configuration)."""

    max_loss_fraction: float
    min_alpha_coverage_cycles: float


@dataclass(frozen=True)
class WindowCounts:
    """What ``screen`` looks at: samples received and lost, α covered [rad]."""

    samples_received: int
    samples_lost: int
    alpha_span_rad: float


@dataclass(frozen=True)
class LearnedUpdate:
    """A learning core update: the new state, its JSON as the ledger stores it, and what
    the learner refused or shrank on the way (in words)."""

    iteration: int
    state_json: str
    limited: bool
    state: RateAwareState
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class Verdict:
    """What happens to a trial: its ledger verdict, the reason, and what to adopt."""

    kind: TrialVerdict
    reason: str | None
    update: LearnedUpdate | None = None  # LEARNED: the state to store and adopt
    revert_to_state_id: int | None = None  # REVERTED: the stored state to restore
    revert_to_iteration: int | None = None
    divergence: str | None = None  # REVERTED: the guard's reason (the axis pauses with it)

    def __post_init__(self) -> None:
        if (self.kind is TrialVerdict.LEARNED) != (self.update is not None):
            raise ValueError("a learned verdict, and only one, carries an update")
        if (self.kind is TrialVerdict.REVERTED) != (self.revert_to_state_id is not None):
            raise ValueError("a reverted verdict, and only one, names the state to restore")


def screen(counts: WindowCounts, limits: TrialLimits) -> str | None:
    """Why the trial cannot be learned from (None: it can be)."""
    total = counts.samples_received + counts.samples_lost
    if counts.samples_received == 0:
        return "refused: no samples received in the trial window"
    loss = counts.samples_lost / total
    if loss > limits.max_loss_fraction:
        return (
            f"refused: {counts.samples_lost} of {total} samples lost ({loss:.1%}), more than "
            f"max_loss_fraction {limits.max_loss_fraction:.1%}"
        )
    coverage = counts.alpha_span_rad / TWO_PI
    if coverage < limits.min_alpha_coverage_cycles:
        return (
            f"refused: the samples cover {coverage:.3f} cycles of alpha, fewer than "
            f"min_alpha_coverage_cycles {limits.min_alpha_coverage_cycles}"
        )
    return None


def judge(
    refusal: str | None,
    update: LearnedUpdate | None,
    divergence: Divergence | None,
) -> Verdict:
    """The verdict from the screen's refusal (or the learning core's), the update, and
    the divergence guard's trip (which overrides a learned update).

    A guard trip without a stored state to go back to cannot be acted on: the trial is
    then judged as if the guard had not tripped (and the reason says so).
    """
    if divergence is not None and divergence.best_state_id is not None:
        reason = (
            f"divergence guard: {divergence.reason}; reverted to iteration "
            f"{divergence.best_iteration} and paused"
        )
        return Verdict(
            TrialVerdict.REVERTED,
            reason,
            revert_to_state_id=divergence.best_state_id,
            revert_to_iteration=divergence.best_iteration,
            divergence=reason,
        )
    note = None
    if divergence is not None:
        note = f"divergence guard tripped ({divergence.reason}) but no stored state to revert to"
    if update is not None:
        said = [r for r in (note, *update.notes) if r]  # what the learner shrank or left out
        return Verdict(TrialVerdict.LEARNED, "; ".join(said) or None, update=update)
    reasons = [r for r in (refusal, note) if r]
    return Verdict(TrialVerdict.REFUSED, "; ".join(reasons) or "refused")
