"""`fig12`: learned shear waveforms after the Fig. 10 campaign against the nominal ones.

The tables of trial 20 (learned from trials 0…19) with the contact regions of each group
shaded: inside contact the learned correction shapes the motion, outside it only the
retraction changes (the δ functions of the slope term).
"""

from __future__ import annotations

import numpy as np

from piezo_ilc.service.experiments.common import (
    TRIAL_COUNT,
    ExperimentOptions,
    ExperimentResult,
    new_figure,
    output_dir,
    save_figure,
)
from piezo_ilc.service.experiments.fig10 import learn_campaign
from piezo_ilc.service.experiments.runner import write_csv

CHANNEL_NAMES = ("c1", "c2", "s1", "s2")


def run(options: ExperimentOptions) -> ExperimentResult:
    actuator = options.actuators[0] if options.actuators else "default"
    last = TRIAL_COUNT - 1
    simulator, campaign = learn_campaign(actuator, options.seed, keep_trials=(last,))
    learned = campaign.snapshots[last].tables_volts  # run in trial 20, learned from 0…19
    nominal = simulator.nominal_volts
    contact = np.asarray(simulator.nominal.contact, dtype=bool)
    angles = 2.0 * np.pi * np.arange(nominal.shape[1]) / nominal.shape[1]
    out = output_dir(options.out_dir)
    rows: list[dict[str, object]] = []
    for index, alpha in enumerate(angles):
        row: dict[str, object] = {"alpha_rad": float(alpha)}
        for channel, name in enumerate(CHANNEL_NAMES):
            row[f"nominal_{name}_v"] = float(nominal[channel, index])
            row[f"learned_{name}_v"] = float(learned[channel, index])
        row["contact_group1"] = int(contact[0, index])
        row["contact_group2"] = int(contact[1, index])
        rows.append(row)
    csv_path = write_csv(out / "fig12.csv", rows)

    figure, axes = new_figure(2, 2, 11.0, 6.0)
    for group in range(2):
        shear = 2 + group
        top, bottom = axes[0][group], axes[1][group]
        top.plot(angles, nominal[shear], "k--", linewidth=1, label="nominal")
        top.plot(angles, learned[shear], "tab:red", linewidth=1, label=f"trial {TRIAL_COUNT - 1}")
        bottom.plot(angles, learned[shear] - nominal[shear], "tab:red", linewidth=1)
        for axis in (top, bottom):
            axis.fill_between(angles, 0, 1, where=contact[group], color="tab:green",
                              alpha=0.12, transform=axis.get_xaxis_transform(),
                              label="in contact" if axis is top else None)
            axis.set_xlim(0.0, 2.0 * np.pi)
        top.set_title(f"{simulator.name}: shear s{group + 1}, seed {options.seed}", fontsize=9)
        top.set_ylabel("[V]")
        bottom.set_ylabel("learned − nominal [V]")
        bottom.set_xlabel("α [rad]")
    axes[0][0].legend(fontsize=7)
    png_path = save_figure(figure, out / "fig12.png")
    correction = learned[2:] - nominal[2:]
    summary = (
        f"learned − nominal shear, trial {TRIAL_COUNT - 1}: "
        f"s1 peak {np.max(np.abs(correction[0])):.2f} V, "
        f"s2 peak {np.max(np.abs(correction[1])):.2f} V; clamps unchanged: "
        f"{bool(np.array_equal(learned[:2], nominal[:2]))}"
    )
    return ExperimentResult("fig12", options.seed, [csv_path], [png_path], summary)
