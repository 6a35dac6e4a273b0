"""Moves to a list of targets, measured on the board's telemetry: for the demo, tests
and benchmarks.

``run_moves`` commands each move through the axis (as an operator would), records the
telemetry of the move and of the hold after it, and measures what a positioning stage
is judged by: the error over a hold once in position, the settling time after the
trajectory ends (the board's clock), and the overshoot past the target.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.api.models import AxisState, MoveParams
from piezo_ilc.service.axis.motion import PlanRecord

if TYPE_CHECKING:
    from piezo_ilc.service.axis.axis import Axis

DEFAULT_HOLD_S = 0.1  # the final error is measured over this long, once in position
# The demo's operating phase: a handful of targets across ±50 µm, both directions.
DEMO_TARGETS_M = (25e-6, -40e-6, 47.5e-6, -12.5e-6, 0.0)
SMOOTHING_S = 0.001  # settling is judged on 1 ms means (encoder noise averaged)
POLL_S = 0.01


@dataclass(frozen=True)
class MoveOutcome:
    """One move as the board's telemetry saw it (metres, seconds of board time)."""

    target_m: float
    start_m: float
    trajectory_s: float  # planned duration of the move
    settle_s: float  # trajectory end -> within tolerance for good (nan: never)
    final_rms_m: float  # RMS(y - target) over the hold
    final_mean_m: float  # mean(y - target) over the hold
    overshoot_m: float  # furthest past the target in the direction of travel (>= 0)
    in_position: bool  # the axis reported it in position


def _smoothed(values: npt.NDArray[np.float64], width: int) -> npt.NDArray[np.float64]:
    if width <= 1 or values.size < width:
        return values
    kernel = np.ones(width) / width
    result: npt.NDArray[np.float64] = np.convolve(values, kernel, mode="same")
    return result


def measure_move(
    plan: PlanRecord,
    time_s: npt.NDArray[np.float64],
    position_m: npt.NDArray[np.float64],
    tolerance_m: float,
    hold_s: float,
    in_position: bool,
) -> MoveOutcome:
    """The figures of one move from its telemetry (pure)."""
    target = plan.target_m
    error = position_m - target
    direction = math.copysign(1.0, target - plan.start_m) if target != plan.start_m else 1.0
    during = time_s >= plan.start_s
    overshoot = max(0.0, float(np.max(direction * error[during]))) if during.any() else 0.0
    hold = time_s >= time_s[-1] - hold_s
    final = error[hold]
    step = float(np.median(np.diff(time_s))) if time_s.size > 1 else 1e-4
    smooth = _smoothed(error, max(1, round(SMOOTHING_S / step)))
    after = time_s >= plan.end_s
    outside = np.flatnonzero(after & (np.abs(smooth) > tolerance_m))
    if not after.any():
        settle = math.nan
    elif outside.size == 0:
        settle = 0.0
    elif outside[-1] + 1 < time_s.size:
        settle = max(0.0, float(time_s[outside[-1] + 1]) - plan.end_s)
    else:
        settle = math.nan
    return MoveOutcome(
        target_m=target,
        start_m=plan.start_m,
        trajectory_s=plan.end_s - plan.start_s,
        settle_s=settle,
        final_rms_m=float(np.sqrt(np.mean(final**2))) if final.size else math.nan,
        final_mean_m=float(np.mean(final)) if final.size else math.nan,
        overshoot_m=overshoot,
        in_position=in_position,
    )


async def run_moves(
    axis: Axis,
    targets_m: Sequence[float],
    *,
    hold_s: float = DEFAULT_HOLD_S,
    max_step_frequency_hz: float | None = None,
    timeout_s: float = 30.0,
) -> list[MoveOutcome]:
    """Move ``axis`` to each target in turn; wait until in position and ``hold_s`` more.

    Raises ``CommandRejected`` (a target beyond the soft limits), ``TimeoutError`` (not
    in position within ``timeout_s``) or ``RuntimeError`` (the axis left operation, e.g.
    faulted, with its reason).
    """
    if axis.board.session is None or axis.state not in (
        AxisState.MOVING, AxisState.JOGGING, AxisState.HOLDING
    ):
        await axis.hold()  # start the operation where the mover stands
        await _until(axis, lambda: axis.board.session is not None
                     and axis.state is AxisState.HOLDING, timeout_s)
    session = axis.board.session
    assert session is not None
    controller = axis.operation.controller
    tolerance = axis.config.operation.position_tolerance_m
    mpc = axis.config.metres_per_count
    outcomes = []
    for target in targets_m:
        before = controller.plans[-1] if controller.plans else None
        stream = session.telemetry()
        times: list[npt.NDArray[np.float64]] = []
        positions: list[npt.NDArray[np.float64]] = []
        try:
            await axis.move(MoveParams(position_m=target,
                                       max_step_frequency_hz=max_step_frequency_hz))
            async with asyncio.timeout(timeout_s):
                in_position_at: float | None = None
                async for chunk in stream:
                    times.append(chunk.time_s)
                    # the machine frame, as the plan records it (errors are the same in both)
                    positions.append(chunk.counts.astype(np.float64) * mpc)
                    if axis.state not in (AxisState.MOVING, AxisState.HOLDING):
                        raise RuntimeError(f"{axis.name} left the move: {axis.state.value} "
                                           f"({axis.reason})")
                    fresh = bool(controller.plans) and controller.plans[-1] is not before
                    if in_position_at is None and fresh and axis.live.in_position:
                        in_position_at = float(chunk.time_s[-1])
                    if in_position_at is not None and chunk.time_s[-1] - in_position_at >= hold_s:
                        break
        finally:
            stream.close()
        plan = controller.plans[-1]
        outcomes.append(measure_move(plan, np.concatenate(times), np.concatenate(positions),
                                     tolerance, hold_s, axis.live.in_position))
    return outcomes


async def _until(axis: Axis, condition: Callable[[], bool], timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not condition():
            if axis.state is AxisState.FAULT:
                raise RuntimeError(f"{axis.name} faulted: {axis.reason}")
            await asyncio.sleep(POLL_S)


async def operating_phase(axis: Axis, targets_m: Sequence[float] = DEMO_TARGETS_M,
                          timeout_s: float = 30.0) -> list[MoveOutcome]:
    """The demo's operating phase after a campaign: move to each target, hold, measure.
    The axis must be at rest (the campaign finished); it is left holding the last target
    (``stop`` ends that)."""
    return await run_moves(axis, targets_m, timeout_s=timeout_s)


def outcome_lines(outcomes: Sequence[MoveOutcome]) -> list[str]:
    """A table of moves for a console (under 80 columns), and its worst values."""
    lines = [f"{'target [um]':>11} {'move [s]':>8} {'settle [s]':>10} {'RMS [nm]':>8} "
             f"{'mean [nm]':>9} {'overshoot [nm]':>14}"]
    for o in outcomes:
        lines.append(f"{o.target_m * 1e6:11.3f} {o.trajectory_s:8.2f} {o.settle_s:10.3f} "
                     f"{o.final_rms_m * 1e9:8.2f} {o.final_mean_m * 1e9:9.2f} "
                     f"{o.overshoot_m * 1e9:14.1f}")
    if outcomes:
        lines.append(
            f"worst: final RMS {max(o.final_rms_m for o in outcomes) * 1e9:.2f} nm over "
            f"{DEFAULT_HOLD_S * 1e3:.0f} ms, settled +{max(o.settle_s for o in outcomes):.3f} "
            f"s, overshoot {max(o.overshoot_m for o in outcomes) * 1e9:.1f} nm"
        )
    return lines
