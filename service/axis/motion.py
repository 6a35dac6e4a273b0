"""Positioning with the learned waveforms: α → y map, board-timed moves, settle. Pure.

The learned waveforms make the mover position linear in the commutation angle,
y ≈ y_ref + κ·(α − α_ref) (``AlphaMap``), so a position target is an α target and a
trajectory in α (``service.axis.trajectory``) is a trajectory in position. A goal becomes
a ``MotionCommand``: the trajectory's segments (piecewise-linear f_α in time), queued on
the board whole, ``lead`` ahead of its clock (protocol v3), and the position target the
board's own loop tracks on its encoder (HOLD, mode TRACK):

    f = f_plan(t) + g·(y_ref(t) − y)/(2πκ),   y_ref(t) = y_target − 2πκ·(cycles still to walk),

limited to a few Hz. That loop runs on the board, at its tick, with no host latency in it:
the approach and the settling are the same whether the host answers in 1 ms or 250 ms
(PROTOCOL.md, "Position hold"; docs/daemon.md has the measurement behind the choice).

The host judges every batch against the reference it was walked by (the following-error
limit and the soft limits, NaN-safe: a NaN is a fault, never a pass) and the settling, all
on the board's clock (telemetry time).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.axis.trajectory import Bounds, Trajectory, plan_move, plan_stop
from piezo_ilc.service.config import OperationSettings
from piezo_ilc.service.errors import TrajectoryError

FloatArray = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi

# A slope estimate further than this from the design κ is not believed (a window with
# slipping contacts, a stalled mover): the map keeps its previous κ.
KAPPA_TRUST_FRACTION = 0.2
# Weight of a new window's slope in the map's running estimate.
KAPPA_SMOOTHING = 0.3
PLANS_KEPT = 100  # recent plans kept for the record


class MotionMode(StrEnum):
    """What the controller is doing (the axis maps each onto its state)."""

    MOVING = "moving"  # a move's trajectory is under way
    JOGGING = "jogging"  # a jog (a move to the soft limit at the jog speed)
    HOLDING = "holding"  # the reference rests at the target; the loop holds it


@dataclass
class AlphaMap:
    """The learned, linear α → y map: y ≈ y_ref + κ·(α − α_ref).

    ``kappa`` starts at the design step size and follows the slope measured over whole
    cycles of real motion (``observe``), which includes the rate-dependent part the
    learned waveforms do not remove.
    """

    design_kappa: float
    kappa: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.design_kappa) and self.design_kappa > 0.0):
            raise ValueError(f"the step size must be finite and > 0, got {self.design_kappa}")
        if self.kappa == 0.0:
            self.kappa = self.design_kappa

    def alpha_for(self, target_m: float, alpha_ref: float, y_ref: float) -> float:
        """The α [rad] at which the mover is at ``target_m``, seen from (α_ref, y_ref)."""
        return alpha_ref + (target_m - y_ref) / self.kappa

    def observe(self, alpha: npt.ArrayLike, position: npt.ArrayLike) -> float | None:
        """Fold the slope of one window of whole cycles into κ; return that slope
        (None when the window is too short or the slope is not believable)."""
        a = np.asarray(alpha, dtype=np.float64)
        y = np.asarray(position, dtype=np.float64)
        if a.ndim != 1 or a.shape != y.shape or a.size < 2:
            return None
        x = a - a.mean()
        sxx = float(x @ x)
        if not (sxx > 0.0 and abs(float(a[-1] - a[0])) >= TWO_PI):
            return None
        slope = float(x @ (y - y.mean())) / sxx
        if not (math.isfinite(slope) and abs(slope / self.design_kappa - 1.0)
                <= KAPPA_TRUST_FRACTION):
            return None
        self.kappa += KAPPA_SMOOTHING * (slope - self.kappa)
        return slope


@dataclass(frozen=True)
class Batch:
    """One telemetry batch as the controller sees it: board time [s], α [rad], y [m]."""

    time_s: FloatArray
    alpha: FloatArray
    position_m: FloatArray

    def __post_init__(self) -> None:
        if not (self.time_s.shape == self.alpha.shape == self.position_m.shape):
            raise ValueError("batch arrays differ in shape")
        if self.time_s.ndim != 1 or self.time_s.size == 0:
            raise ValueError("a batch holds at least one sample")

    @property
    def now_s(self) -> float:
        return float(self.time_s[-1])


@dataclass(frozen=True)
class Goal:
    """What the operator asked for: a move, a jog or a hold."""

    mode: MotionMode
    target_m: float | None = None  # a move (and the jog's limit)
    max_hz: float | None = None  # a move's own bound, or the jog's speed in f


@dataclass(frozen=True)
class MotionCommand:
    """A motion for the board: ``segments`` (duration [s], end f [Hz]) from ``start_s`` on
    its clock, the position its loop tracks them onto, and the κ of the plan."""

    start_s: float
    segments: tuple[tuple[float, float], ...]
    target_m: float
    kappa: float
    streamed: bool = False  # a jog: queued lead ahead as it goes, not whole


@dataclass(frozen=True)
class ControlOutput:
    """The controller's answer to one batch."""

    step_frequency_hz: float  # what the plan runs at the batch's last sample
    mode: MotionMode
    in_position: bool
    target_m: float
    following_error_m: float  # largest |y_ref − y| in the batch
    trajectory_done: bool
    fault: str | None = None  # set: halt the board now, with this reason
    fault_time_s: float | None = None  # board time of the first sample at fault
    motion: MotionCommand | None = None  # set: queue this on the board now


@dataclass(frozen=True)
class PlanRecord:
    """A planned motion, on the board's clock (for the status, tests and the demo)."""

    mode: MotionMode
    target_m: float
    start_m: float  # the reference where it started
    start_s: float  # board time of its start
    end_s: float  # board time its trajectory ends


@dataclass
class _Reference:
    """A planned trajectory and its anchor in position."""

    trajectory: Trajectory
    start_s: float  # board time of the trajectory's t = 0
    anchor_cycles: float
    anchor_m: float
    kappa: float
    target_m: float

    def at(self, times: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Reference position [m] and trajectory f [Hz] at board times."""
        s, f = self.trajectory.sample(times - self.start_s)
        return self.anchor_m + TWO_PI * self.kappa * (s - self.anchor_cycles), f

    def state_at(self, time_s: float) -> tuple[float, float, float]:
        """(cycles, f, y_ref) at one board time."""
        s, f = self.trajectory.sample(time_s - self.start_s)
        cycles = float(s)
        return cycles, float(f), self.anchor_m + TWO_PI * self.kappa * (cycles - self.anchor_cycles)

    def done(self, time_s: float) -> bool:
        return time_s - self.start_s >= self.trajectory.duration_s

    @property
    def end_s(self) -> float:
        return self.start_s + self.trajectory.duration_s


@dataclass
class SettleDetector:
    """In position: |y − target| within the tolerance for ``hold_s`` without a break."""

    tolerance_m: float
    hold_s: float
    _since: float | None = field(default=None, init=False)
    in_position: bool = field(default=False, init=False)

    def reset(self) -> None:
        self._since, self.in_position = None, False

    def feed(self, time_s: float, error_m: float) -> bool:
        """One batch (its mean error, at its last sample's time); the current verdict."""
        if abs(error_m) > self.tolerance_m:
            self._since, self.in_position = None, False
            return False
        if self._since is None:
            self._since = time_s
        if time_s - self._since >= self.hold_s:
            self.in_position = True
        return self.in_position


class MotionController:
    """Goals in, one step frequency per telemetry batch out (pure, board clock).

    Parameters
    ----------
    settings : OperationSettings
        Limits, gains, tolerances of ``[actuators.operation]``.
    design_kappa : float
        The learned step size κ [m/rad] (the learning design's).
    """

    def __init__(self, settings: OperationSettings, design_kappa: float) -> None:
        self.settings = settings
        self.map = AlphaMap(design_kappa)
        self.settle = SettleDetector(settings.position_tolerance_m, settings.settle_hold_s)
        self._reference: _Reference | None = None
        # the reference a new plan replaces: still what the board walks until its start
        self._previous: _Reference | None = None
        self._mode = MotionMode.HOLDING
        self._pending: Goal | None = None
        self._last_time: float | None = None
        self.plans: deque[PlanRecord] = deque(maxlen=PLANS_KEPT)

    @property
    def mode(self) -> MotionMode:
        return self._mode

    @property
    def target_m(self) -> float | None:
        return None if self._reference is None else self._reference.target_m

    @property
    def remaining_cycles(self) -> float:
        """Cycles the reference still has to walk in its current plan (>= 0)."""
        if self._reference is None or self._last_time is None:
            return 0.0
        cycles, _, _ = self._reference.state_at(self._last_time)
        return abs(self._reference.trajectory.end_cycles - cycles)

    def forget(self) -> None:
        """Drop the reference (a new run anchors afresh; a goal not yet taken stays)."""
        self._reference, self._previous = None, None
        self._mode = MotionMode.HOLDING
        self._last_time = None
        self.settle.reset()

    def command(self, goal: Goal) -> None:
        """Take ``goal`` at the next batch (a later goal replaces one not yet taken)."""
        self._pending = goal

    # -- planning -------------------------------------------------------------------------
    def check_target(self, target_m: float) -> str | None:
        """Why a move to ``target_m`` is refused (None: it is not)."""
        s = self.settings
        if not math.isfinite(target_m):
            return f"target {target_m!r} m is not a finite number"
        if target_m > s.max_position_m:
            return (f"target {target_m:.9g} m is beyond the soft limit max_position_m = "
                    f"{s.max_position_m:.9g} m")
        if target_m < s.min_position_m:
            return (f"target {target_m:.9g} m is beyond the soft limit min_position_m = "
                    f"{s.min_position_m:.9g} m")
        return None

    def jog_goal(self, velocity_m_per_s: float) -> Goal:
        """A jog as the move it is: to the soft limit ahead, at the jog's step frequency
        (ValueError naming the bound it exceeds)."""
        if not (math.isfinite(velocity_m_per_s) and velocity_m_per_s != 0.0):
            raise ValueError(f"jog velocity must be finite and non-zero, got {velocity_m_per_s}")
        hz = abs(velocity_m_per_s) / (TWO_PI * self.map.kappa)
        bound = self.settings.max_step_frequency_hz
        if hz > bound:
            raise ValueError(
                f"jog at {velocity_m_per_s:g} m/s needs f_alpha {hz:.4g} Hz, above "
                f"max_step_frequency_hz = {bound:g} Hz"
            )
        s = self.settings
        limit = s.max_position_m if velocity_m_per_s > 0.0 else s.min_position_m
        return Goal(MotionMode.JOGGING, limit, hz)

    def _plan(self, goal: Goal, batch: Batch, start_s: float) -> MotionCommand:
        """Plan ``goal`` from ``start_s`` (the board's clock, lead included) on."""
        reference = self._reference
        if reference is None:
            # first goal: from the measurement, at rest (telemetry taken after ENABLE)
            cycles = float(batch.alpha[-1]) / TWO_PI
            f0 = 0.0
            y0 = float(np.mean(batch.position_m))
            start_s = max(start_s, batch.now_s)
        else:
            cycles, f0, y0 = reference.state_at(start_s)
        kappa = self.map.kappa
        settings = self.settings
        bound = goal.max_hz if goal.max_hz is not None else settings.max_step_frequency_hz
        bounds = Bounds(bound, settings.max_step_rate_hz_per_s,
                        settings.landing_step_frequency_hz, settings.landing_rate_hz_per_s)
        if goal.mode is MotionMode.HOLDING:
            trajectory = plan_stop(cycles, f0, bounds)
            _, _, target = _Reference(trajectory, start_s, cycles, y0, kappa, 0.0).state_at(
                start_s + trajectory.duration_s)
        else:
            assert goal.target_m is not None
            target = goal.target_m
            target_cycles = cycles + (target - y0) / (TWO_PI * kappa)
            trajectory = plan_move(cycles, f0, target_cycles, bounds)
        self._previous = reference
        self._reference = _Reference(trajectory, start_s, cycles, y0, kappa, target)
        self._mode = goal.mode if trajectory.segments else MotionMode.HOLDING
        self.settle.reset()
        self.plans.append(
            PlanRecord(goal.mode, target, y0, start_s, start_s + trajectory.duration_s)
        )
        segments = tuple((seg.duration_s, seg.end_hz) for seg in trajectory.segments)
        return MotionCommand(start_s, segments, target, kappa,
                             streamed=goal.mode is MotionMode.JOGGING)

    def _reference_at(self, times: FloatArray) -> FloatArray:
        """y_ref at board times: the previous plan before the current one starts."""
        reference = self._reference
        assert reference is not None
        y_ref, _ = reference.at(times)
        previous = self._previous
        if previous is not None:
            before = times < reference.start_s
            if np.any(before):
                y_ref[before], _ = previous.at(times[before])
            else:
                self._previous = None  # the board walks the current plan now
        return y_ref

    # -- the loop -------------------------------------------------------------------------
    def step(self, batch: Batch, plan_start_s: float | None = None) -> ControlOutput:
        """Judge ``batch``; plan a goal given since (from ``plan_start_s`` on the board's
        clock: its time now plus the lead; default the batch's last sample)."""
        s = self.settings
        start_s = batch.now_s if plan_start_s is None else plan_start_s
        motion: MotionCommand | None = None
        if self._reference is None:  # no goal yet: hold where the mover is
            motion = self._plan(Goal(MotionMode.HOLDING), batch, start_s)
        reference = self._reference
        assert reference is not None
        # the batch is judged against the reference it was walked by, before a new goal
        y_ref = self._reference_at(batch.time_s)
        errors = np.abs(y_ref - batch.position_m)
        following = float(np.max(errors))
        limit = s.following_error_limit_m
        if not following <= limit:  # NaN-safe: a NaN error is a fault
            over = int(np.argmax(~(errors <= limit)))
            return self._fault(
                f"following error {following * 1e9:.0f} nm exceeds following_error_limit_m "
                f"= {limit * 1e9:.0f} nm (position {float(batch.position_m[over]):.9g} m, "
                f"reference {float(y_ref[over]):.9g} m)",
                batch, following, float(batch.time_s[over]))
        y = float(batch.position_m[-1])
        if not (s.min_position_m - limit <= y <= s.max_position_m + limit):
            return self._fault(
                f"position {y:.9g} m is outside the soft limits [{s.min_position_m:.9g}, "
                f"{s.max_position_m:.9g}] m", batch, following, batch.now_s)
        if self._pending is not None:
            goal, self._pending = self._pending, None
            try:
                motion = self._plan(goal, batch, start_s)
            except TrajectoryError as exc:
                return self._fault(f"cannot plan the motion: {exc}", batch)
            reference = self._reference
            assert reference is not None
        now = batch.now_s
        self._last_time = now
        done = reference.done(now)
        if done and self._mode is not MotionMode.HOLDING:
            self._mode = MotionMode.HOLDING
        _, f_now, _ = reference.state_at(now)
        if done:
            in_position = self.settle.feed(now, float(np.mean(batch.position_m))
                                           - reference.target_m)
        else:
            in_position = False
        return ControlOutput(f_now, self._mode, in_position, reference.target_m, following,
                             done, motion=motion)

    def _fault(self, reason: str, batch: Batch, following: float = 0.0,
               at_s: float | None = None) -> ControlOutput:
        target = self._reference.target_m if self._reference is not None else float(
            batch.position_m[-1])
        self._reference, self._previous = None, None
        self._pending = None
        self.settle.reset()
        return ControlOutput(0.0, self._mode, False, target, following, True, fault=reason,
                             fault_time_s=batch.now_s if at_s is None else at_s)
