"""A figure in the style of the paper's Fig. 3 for one closed-loop run of the functional
task: the task's phases on top, then (a) the EMG envelopes, (b) the true and the classified
intent with the model updates, (c) the true motor command and the one sent to the motor,
(d) the encoder with every intent onset, its response and the spurious motions, (e) the
finger joint angle. The arm's time off the table is shaded in every panel.

matplotlib's object API on an Agg canvas, as ``experiment_figure``: no pyplot state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from orthosis.functional_task import PHASES, FunctionalTask, TaskPhase
from orthosis.studies.experiment_report import DISPLAY_NAMES
from orthosis.studies.trial_metrics import (
    HOLD,
    TICK_S,
    TendonRange,
    TrialScore,
    TrialTrace,
    phase_ticks,
    response_latencies,
    spurious_motions,
)
from orthosis_services.cli.experiment_figure import PREDICTION_COLOUR, TRUTH_COLOUR

OFF_TABLE_SHADE = "#e6eef6"
BUTTON_SHADE = "#f8d8d8"
PHASE_COLOURS = {
    TaskPhase.SETTLE: "#d9d9d9",
    TaskPhase.REACH: "#f4a582",
    TaskPhase.GRASP: "#92c5de",
    TaskPhase.CARRY: "#4393c3",
    TaskPhase.RELEASE: "#d6604d",
    TaskPhase.RETURN: "#bababa",
}
LETTERS = "abcde"


def _shade(ax: Axes, task: FunctionalTask, trace: TrialTrace) -> None:
    for phase, _, first, end in phase_ticks(task):
        if not PHASES[phase].arm_on_table:
            ax.axvspan(first * TICK_S, end * TICK_S, color=OFF_TABLE_SHADE, lw=0, zorder=0)
    pressed = np.flatnonzero(np.diff(np.concatenate([[0], trace.button.astype(int), [0]])))
    for start, end in zip(pressed[::2], pressed[1::2], strict=True):
        ax.axvspan(start * TICK_S, end * TICK_S, color=BUTTON_SHADE, lw=0, zorder=0)


def _phase_strip(ax: Axes, task: FunctionalTask) -> None:
    for phase, cycle, first, end in phase_ticks(task):
        ax.axvspan(first * TICK_S, end * TICK_S, color=PHASE_COLOURS[phase], lw=0)
        if phase == TaskPhase.REACH:
            ax.text(first * TICK_S + 0.1, 0.5, str(cycle), va="center", fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_yticks([])
    ax.tick_params(axis="x", labelbottom=False, bottom=False)
    handles = [Patch(color=PHASE_COLOURS[p], label=p.value) for p in TaskPhase]
    ax.legend(
        handles=handles, loc="lower left", bbox_to_anchor=(0, 1.0), ncols=6, fontsize=8,
        frameon=False,
    )  # fmt: skip


def _emg_panel(ax: Axes, trace: TrialTrace) -> None:
    times = trace.times_s
    for channel in range(trace.emg.shape[1]):
        ax.plot(times, trace.emg[:, channel], lw=0.6, label=f"e{channel + 1}")
    ax.set_ylabel("EMG (Myo units)", fontsize=9)
    ax.legend(loc="upper right", ncols=8, fontsize=7, framealpha=0.9)


def _intent_panel(ax: Axes, trace: TrialTrace) -> None:
    times = trace.times_s
    ax.step(times, trace.true_intents, where="post", color=TRUTH_COLOUR, lw=2.2, label="true")
    ax.step(times, trace.intents, where="post", color=PREDICTION_COLOUR, lw=1.0, label="classified")
    if trace.update_ticks:
        updates = times[np.asarray(trace.update_ticks, dtype=np.int64)]
        ax.vlines(updates, -0.45, -0.2, color="black", lw=1.0, label="model update")
    ax.set_ylim(-0.5, 2.4)
    ax.set_yticks([0, 1, 2], ["relax", "open", "close"], fontsize=9)
    ax.legend(loc="upper right", ncols=3, fontsize=8, framealpha=0.9)


def _command_panel(ax: Axes, trace: TrialTrace) -> None:
    times = trace.times_s
    sent = np.where(trace.commands == HOLD, 0.5, trace.commands.astype(np.float64))
    ax.step(times, trace.true_commands, where="post", color=TRUTH_COLOUR, lw=2.2, label="true")
    ax.step(times, sent, where="post", color=PREDICTION_COLOUR, lw=1.0, label="sent (C frames)")
    ax.set_ylim(-0.2, 1.35)
    ax.set_yticks([0, 0.5, 1], ["extend tendon\n(close)", "hold", "retract tendon\n(open)"])
    ax.tick_params(axis="y", labelsize=8)
    ax.legend(loc="upper right", ncols=2, fontsize=8, framealpha=0.9)


def _encoder_panel(ax: Axes, trace: TrialTrace, tendon: TendonRange) -> None:
    times = trace.times_s
    ax.plot(times, trace.encoder_counts, color="black", lw=1.0, label="encoder")
    responses = response_latencies(trace.true_commands, trace.encoder_counts, tendon)
    onsets = np.asarray(responses.onset_ticks, dtype=np.int64)
    ax.vlines(times[onsets], tendon.extended_counts, tendon.retracted_counts, color=TRUTH_COLOUR,
              lw=0.8, ls=":", label="intent onset")  # fmt: skip
    answered = np.asarray(responses.response_ticks, dtype=np.int64)
    ax.plot(times[answered], trace.encoder_counts[answered], "v", color="tab:green", ms=5,
            label="response")  # fmt: skip
    motions = spurious_motions(trace.true_commands, trace.encoder_counts)
    spurious = [motion.start for motion in motions]
    if spurious:
        starts = np.asarray(spurious, dtype=np.int64)
        ax.plot(times[starts], trace.encoder_counts[starts], "x", color="tab:red", ms=7, mew=2,
                label="spurious motion")  # fmt: skip
    ax.set_ylabel("encoder (counts)", fontsize=9)
    stroke = tendon.retracted_counts - tendon.extended_counts
    ax.set_ylim(tendon.extended_counts - 0.1 * stroke, tendon.retracted_counts + 0.35 * stroke)
    ax.legend(loc="upper right", ncols=4, fontsize=8, framealpha=0.9)


def _joint_panel(ax: Axes, trace: TrialTrace) -> None:
    ax.plot(trace.times_s, trace.joint_angle_rad, color="tab:brown", lw=0.8)
    ax.set_ylabel("finger flexion (rad)", fontsize=9)


def trial_figure(
    trace: TrialTrace,
    score: TrialScore,
    task: FunctionalTask,
    tendon: TendonRange,
    title: str,
) -> Figure:
    """The figure of one run (about 1400 × 1300 px at 100 dpi)."""
    figure = Figure(figsize=(14, 13), layout="constrained")
    FigureCanvasAgg(figure)
    grid = figure.add_gridspec(6, 1, height_ratios=[0.25, 1.2, 0.9, 0.8, 1.1, 0.8])
    strip = figure.add_subplot(grid[0])
    _phase_strip(strip, task)
    panels = [figure.add_subplot(grid[i], sharex=strip) for i in range(1, 6)]
    titles = ("EMG envelopes", "intent", "motor command", "tendon", "finger joint angle")
    for letter, ax, name in zip(LETTERS, panels, titles, strict=True):
        _shade(ax, task, trace)
        ax.set_title(f"({letter}) {name}", loc="left", fontsize=10)
        ax.set_xlim(0, trace.ticks * TICK_S)
    emg, intent, command, encoder, joint = panels
    _emg_panel(emg, trace)
    _intent_panel(intent, trace)
    _command_panel(command, trace)
    _encoder_panel(encoder, trace, tendon)
    _joint_panel(joint, trace)
    for ax in panels[:-1]:
        ax.tick_params(axis="x", labelbottom=False)
    panels[-1].set_xlabel("time (s); shaded: arm off the table")
    median, p90 = score.response_latency_s_median, score.response_latency_s_p90
    latency = "—" if np.isnan(median) else f"{median:.2f} s (p90 {p90:.2f} s)"
    figure.suptitle(
        f"{title} — {DISPLAY_NAMES.get(trace.method, trace.method)}\n"
        f"motor-command accuracy {100 * score.motor_command_accuracy:.1f} %, response latency "
        f"{latency}, {score.spurious_motions_per_min:.2f} spurious motions/min, "
        f"{score.handovers}/{score.cycles} handovers, {score.oracle_updates} oracle updates",
        x=0.01,
        ha="left",
        fontsize=12,
    )
    return figure


def write_trial_figure(
    trace: TrialTrace,
    score: TrialScore,
    task: FunctionalTask,
    tendon: TendonRange,
    path: Path,
    *,
    title: str,
    dpi: int = 100,
) -> None:
    """Render ``trial_figure`` as a PNG at ``path``."""
    trial_figure(trace, score, task, tendon, title).savefig(path, dpi=dpi, format="png")
