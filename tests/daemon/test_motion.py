"""The position loop on a model actuator (pure): moves settle, faults halt, map and windows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.constants import SegmentRefusal
from piezo_ilc.drivers.protocol.motion import MotionPlan
from piezo_ilc.service.axis.motion import (
    AlphaMap,
    Batch,
    ControlOutput,
    Goal,
    MotionCommand,
    MotionController,
    MotionMode,
    SettleDetector,
)
from piezo_ilc.service.axis.motion_windows import MotionWindows
from piezo_ilc.service.config import OperationSettings

KAPPA = 3e-7
TWO_PI = 2.0 * math.pi
TICK = 100  # samples per batch, 10 kHz


class ModelActuator:
    """y = κ_true·α + a periodic residual + noise, driven as the board drives it (protocol
    v3): a queued plan (``drivers.protocol.motion``) and the HOLD loop on the encoder."""

    def __init__(self, kappa_true: float = KAPPA * 1.01, seed: int = 0,
                 lead_s: float = 0.25) -> None:
        self.kappa_true = kappa_true
        self.alpha = 0.0
        self.f = 0.0
        self.t = 0.0
        self.tick = 0
        self.lead_s = lead_s
        self.plan = MotionPlan()
        self.hold: MotionCommand | None = None
        self.gain = 40.0
        self.max_correction_hz = 2.0
        self.y_last = 0.0
        self.jammed_at: float | None = None  # position frozen from then on
        self._y_jam = 0.0
        self.rng = np.random.default_rng(seed)

    def position(self, alpha: np.ndarray) -> np.ndarray:
        return self.kappa_true * alpha + 2e-9 * np.sin(alpha) + self.rng.normal(0, 1e-9,
                                                                               alpha.size)

    def execute(self, motion: MotionCommand) -> None:
        tick = round(motion.start_s * 1e4)
        for duration_s, end_hz in motion.segments:
            ticks = max(1, round(duration_s * 1e4))
            assert self.plan.insert(tick, ticks, end_hz, self.tick) is SegmentRefusal.NONE
            tick += ticks
        self.hold = motion

    def _correction_hz(self) -> float:
        if self.hold is None:
            return 0.0
        per_cycle = TWO_PI * self.hold.kappa
        reference = self.hold.target_m - per_cycle * self.plan.remaining_cycles(self.tick)
        correction = self.gain * (reference - self.y_last) / per_cycle
        return max(-self.max_correction_hz, min(self.max_correction_hz, correction))

    def batch(self) -> Batch:
        f = self.plan.frequencies(self.tick, TICK) + self._correction_hz()
        self.plan.drop_done(self.tick + TICK)
        alpha = self.alpha + TWO_PI * np.cumsum(f) / 1e4
        time_s = self.t + np.arange(1, TICK + 1) / 1e4
        y = self.position(alpha)
        if self.jammed_at is not None:
            y = np.where(time_s >= self.jammed_at, self._y_jam, y)
        elif self.jammed_at is None:
            self._y_jam = float(y[-1])
        self.alpha, self.t, self.f = float(alpha[-1]), float(time_s[-1]), float(f[-1])
        self.tick += TICK
        self.y_last = float(y[-1])
        self.peak_hz = max(getattr(self, "peak_hz", 0.0), float(np.max(np.abs(f))))
        return Batch(time_s, alpha, y)

    def run(self, controller: MotionController, seconds: float) -> list[ControlOutput]:
        outputs = []
        for _ in range(round(seconds / (TICK / 1e4))):
            out = controller.step(self.batch(), self.t + self.lead_s)
            outputs.append(out)
            if out.motion is not None and out.fault is None:
                self.execute(out.motion)
            if out.fault is not None:
                self.plan.clear()
                self.hold = None
                break
        return outputs


def _settings(**overrides: float) -> OperationSettings:
    return OperationSettings.model_validate({"min_position_m": -60e-6,
                                             "max_position_m": 60e-6, **overrides})


@pytest.mark.parametrize("target", [37e-6, -12.5e-6, 0.4e-6])
def test_a_move_lands_on_target_and_holds(target: float) -> None:
    plant = ModelActuator()
    controller = MotionController(_settings(), KAPPA)
    controller.command(Goal(MotionMode.MOVING, target))
    outputs = plant.run(controller, 3.0)
    modes = [o.mode for o in outputs]
    assert MotionMode.MOVING in modes and modes[-1] is MotionMode.HOLDING
    assert outputs[-1].in_position and outputs[-1].fault is None
    final = np.mean(plant.batch().position_m) - target
    assert abs(final) < 3e-9
    assert plant.peak_hz <= 21.0 + 2.0  # the bound plus the board loop's correction limit
    done = next(i for i, o in enumerate(outputs) if o.trajectory_done)
    settled = next(i for i, o in enumerate(outputs) if o.in_position)
    assert (settled - done) * TICK / 1e4 < 0.3


def test_a_new_goal_replans_from_the_reference_and_hold_brakes() -> None:
    plant = ModelActuator()
    controller = MotionController(_settings(), KAPPA)
    controller.command(Goal(MotionMode.MOVING, 50e-6))
    plant.run(controller, 0.5)  # cruising at 21 Hz
    controller.command(Goal(MotionMode.HOLDING))
    outputs = plant.run(controller, 1.5)
    assert outputs[-1].mode is MotionMode.HOLDING and outputs[-1].in_position
    stop = outputs[-1].target_m
    assert 0.0 < stop < 50e-6  # stopped short of the move's target, ahead of the brake
    assert max(o.following_error_m for o in outputs) < 200e-9


def test_soft_limits_refuse_targets_with_the_reason() -> None:
    controller = MotionController(_settings(), KAPPA)
    assert controller.check_target(10e-6) is None
    reason = controller.check_target(61e-6)
    assert reason is not None and "max_position_m" in reason and "soft limit" in reason
    assert "min_position_m" in (controller.check_target(-1.0) or "")
    assert "finite" in (controller.check_target(math.nan) or "")


def test_a_jog_is_a_move_to_the_limit_ahead_at_its_speed() -> None:
    controller = MotionController(_settings(), KAPPA)
    goal = controller.jog_goal(-10e-6)
    assert goal.mode is MotionMode.JOGGING and goal.target_m == -60e-6
    assert goal.max_hz == pytest.approx(10e-6 / (TWO_PI * KAPPA))
    with pytest.raises(ValueError, match="max_step_frequency_hz"):
        controller.jog_goal(1e-3)
    with pytest.raises(ValueError, match="non-zero"):
        controller.jog_goal(0.0)


def test_a_jammed_mover_is_a_following_error_fault() -> None:
    plant = ModelActuator()
    controller = MotionController(_settings(following_error_limit_m=0.5e-6), KAPPA)
    controller.command(Goal(MotionMode.MOVING, 40e-6))
    plant.run(controller, 0.3)
    plant.jammed_at = plant.t
    outputs = plant.run(controller, 1.0)
    fault = outputs[-1]
    assert fault.fault is not None and "following error" in fault.fault
    assert fault.step_frequency_hz == 0.0
    # detected within one batch of the error crossing the limit (40 µm/s: 12.5 ms)
    assert (plant.t - plant.jammed_at) < 0.5e-6 / 40e-6 + 0.02


def test_leaving_the_soft_limits_is_a_fault() -> None:
    plant = ModelActuator()
    controller = MotionController(_settings(), KAPPA)
    plant.alpha = 70e-6 / plant.kappa_true  # pushed out beyond max + margin
    out = controller.step(plant.batch())
    assert out.fault is not None and "soft limits" in out.fault


def test_the_map_follows_the_measured_slope_and_ignores_nonsense() -> None:
    kappa_map = AlphaMap(KAPPA)
    alpha = np.linspace(0.0, 5 * TWO_PI, 5000)
    assert kappa_map.observe(alpha, 1.02 * KAPPA * alpha) == pytest.approx(1.02 * KAPPA)
    assert kappa_map.kappa == pytest.approx(KAPPA * (1 + 0.02 * 0.3))
    assert kappa_map.observe(alpha, 2.0 * KAPPA * alpha) is None  # not believable
    assert kappa_map.observe(alpha[:100], KAPPA * alpha[:100]) is None  # under a cycle
    assert kappa_map.alpha_for(3e-6, 1.0, 0.0) == pytest.approx(1.0 + 3e-6 / kappa_map.kappa)


def test_settle_needs_the_tolerance_for_the_whole_hold_time() -> None:
    settle = SettleDetector(tolerance_m=5e-9, hold_s=0.05)
    assert not settle.feed(0.00, 1e-9)
    assert not settle.feed(0.04, 1e-9)
    assert settle.feed(0.05, -2e-9)
    assert not settle.feed(0.06, 6e-9)  # out again
    assert not settle.feed(0.10, 0.0)


def _walk(f_of_t: np.ndarray, alpha0: float = 0.0) -> tuple[np.ndarray, ...]:
    t = np.arange(f_of_t.size) / 1e4
    alpha = alpha0 + TWO_PI * np.cumsum(f_of_t) / 1e4
    counts = np.round(alpha * 1000).astype(np.int64)
    return t, alpha, counts, np.arange(f_of_t.size, dtype=np.int64)


def _feed(windows: MotionWindows, stream: tuple[np.ndarray, ...]) -> list:
    found = []
    t, a, c, q = stream
    for start in range(0, a.size, TICK):
        s = slice(start, start + TICK)
        window = windows.feed(t[s], a[s], c[s], q[s])
        if window is not None:
            found.append(window)
            windows.resume()
    return found


def test_windows_are_whole_cycles_of_one_direction_with_any_speed_profile() -> None:
    ramp = np.concatenate([np.zeros(2000), np.linspace(0, 21, 1000), np.full(6000, 21.0),
                           np.linspace(21, 0, 1000), np.zeros(2000),
                           np.full(5000, -15.0)])
    found = _feed(MotionWindows(cycles=3), _walk(ramp))
    forward = [w for w in found if w.direction > 0]
    backward = [w for w in found if w.direction < 0]
    assert len(forward) == 4 and len(backward) == 2
    for window in found:
        assert window.alpha_span_rad == pytest.approx(3 * TWO_PI, abs=0.02)
        assert np.all(np.diff(window.direction * window.alpha) >= 0.0)
        assert window.samples_lost == 0
    assert forward[0].alpha[0] == pytest.approx(0.0, abs=1e-3)  # from the start of the move


def test_windows_wait_after_each_one_and_skip_standing_still() -> None:
    windows = MotionWindows(cycles=2)
    t, a, c, q = _walk(np.full(5000, 10.0))
    assert windows.feed(t[:3000], a[:3000], c[:3000], q[:3000]) is not None
    assert windows.waiting
    assert windows.feed(t[3000:], a[3000:], c[3000:], q[3000:]) is None
    still = _walk(np.zeros(5000), alpha0=3.0)
    windows.resume()
    assert _feed(windows, still) == []
