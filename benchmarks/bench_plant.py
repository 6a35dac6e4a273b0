"""Benchmark of the plant: simulated time / wall time, one core.

Run: ``.venv/bin/python benchmarks/bench_plant.py``. Prints, for both shipped actuators,
the cost of a 1 s trial at 10 kHz (whole-trial runner, no warm-up) at several step
frequencies, and of feeding the same samples in 100-sample chunks as the simulated board
does. Reports the median of several repeats; nothing is asserted (the machine is shared).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from piezo_ilc.sim_bus.plant import (
    ActuatorParams,
    StepperPlant,
    load_actuator,
    reference_tables,
    run_trial,
)

REQUIRED_RATIO = 50.0  # the target: 1 s of simulation in at most 20 ms


def median_seconds(action: object, repeats: int) -> tuple[float, float]:
    """Median wall time and median CPU time of ``action()`` over ``repeats`` runs.

    CPU time (this process only) is printed next to wall time because the machine is
    shared: other processes stretch the wall time, not the CPU time.
    """
    assert callable(action)
    action()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        action()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--duration", type=float, default=1.0, help="simulated seconds")
    args = parser.parse_args()
    duration = args.duration
    print(f"plant benchmark: {duration:g} s trials at 10 kHz, median of {args.repeats}")
    print(f"{'actuator':<18}{'f_alpha':>8}{'mode':>10}{'wall ms':>10}{'sim/wall':>10}"
          f"{'cpu ms':>10}{'sim/cpu':>10}")
    worst = float("inf")
    for name in ("default", "stiff-hysteretic"):
        params = load_actuator(name)
        tables = reference_tables(params)
        for f_alpha in (1.0, 10.0, 21.0):

            def whole(
                f: float = f_alpha, p: ActuatorParams = params, t: np.ndarray = tables
            ) -> None:
                run_trial(p, t, f, duration, warmup_s=0.0)

            record = run_trial(params, tables, f_alpha, duration, warmup_s=0.0)
            volts = record.volts

            def chunked(v: np.ndarray = volts, p: ActuatorParams = params) -> None:
                plant = StepperPlant(p)
                for start in range(0, v.shape[1], 100):
                    plant.step(v[:, start : start + 100])

            for mode, action in (("trial", whole), ("chunk100", chunked)):
                seconds, cpu = median_seconds(action, args.repeats)
                ratio = duration / seconds
                if mode == "trial":
                    worst = min(worst, ratio)
                print(f"{name:<18}{f_alpha:>8.1f}{mode:>10}{seconds * 1e3:>10.2f}{ratio:>10.0f}"
                      f"{cpu * 1e3:>10.2f}{duration / max(cpu, 1e-9):>10.0f}")
    print()
    print("what it costs: 1 s at f_alpha = 10 Hz, default actuator, effects added one by one")
    base = load_actuator("default")
    tables = reference_tables(base)
    steps: list[tuple[str, ActuatorParams]] = [("ideal (no disturbance)", base.ideal())]
    for label, changes in (
        ("+ amplifier lag", {"amplifier_lag": True}),
        ("+ creep (rate gain)", {"creep": True}),
        ("+ Prandtl-Ishlinskii", {"hysteresis_model": "prandtl-ishlinskii"}),
        ("+ encoder noise", {"encoder_noise_m": base.encoder_noise_m}),
        ("(Bouc-Wen instead of PI)", {"hysteresis_model": "bouc-wen"}),
        ("(4 contact sub-steps)", {"contact_substeps": 4}),
    ):
        previous = steps[-1][1] if not label.startswith("(") else steps[4][1]
        steps.append((label, previous.replace(**changes)))
    for label, variant in steps:

        def trial(p: ActuatorParams = variant) -> None:
            run_trial(p, tables, 10.0, duration, warmup_s=0.0)

        seconds, cpu = median_seconds(trial, args.repeats)
        print(f"  {label:<28}{seconds * 1e3:>8.2f} ms wall{cpu * 1e3:>8.2f} ms cpu")
    verdict = "meets" if worst >= REQUIRED_RATIO else "MISSES"
    print(f"slowest whole trial (wall): {worst:.0f}x real time "
          f"({verdict} the {REQUIRED_RATIO:.0f}x target)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
