"""Fig. 3 of the paper for the synthetic experiment: (a)–(d) ground-truth and predicted motor
commands of the four methods on one test recording with its conditions marked on top, and
(e)–(g) DSSM-partial's confidence in each class over the third condition.

Built with matplotlib's object API on an Agg canvas: no pyplot, so no global figure state
and no display backend is ever touched.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from orthosis.algorithm.methods import METHODS
from orthosis.intents import Intent
from orthosis.model.model_file import Method
from orthosis.studies.experiment import FigureTrace
from orthosis.studies.experiment_report import DISPLAY_NAMES

TRUTH_COLOUR = "tab:blue"
PREDICTION_COLOUR = "tab:orange"
CONDITION_SHADES = ("#f2f2f2", "#e0e8f0", "#f6ead8")
CLASS_COLOURS = {Intent.RELAX: "tab:green", Intent.OPEN: "tab:red", Intent.CLOSE: "tab:purple"}
LETTERS = "abcdefg"


def _shade_conditions(ax: Axes, trace: FigureTrace) -> None:
    for (_, start, end), shade in zip(trace.conditions, CONDITION_SHADES, strict=False):
        ax.axvspan(start, end, color=shade, zorder=0, linewidth=0)


def _condition_strip(ax: Axes, trace: FigureTrace) -> None:
    """The conditions named on top, as the paper marks them."""
    _shade_conditions(ax, trace)
    for number, (title, start, end) in enumerate(trace.conditions, start=1):
        ax.text(
            (start + end) / 2,
            0.5,
            f"condition {number}: {title}",
            ha="center",
            va="center",
            fontsize=11,
            fontweight="bold",
        )
    ax.set_ylim(0, 1)
    ax.set_yticks([])
    ax.tick_params(axis="x", labelbottom=False, bottom=False)
    for spine in ax.spines.values():
        spine.set_visible(False)


def _command_panel(ax: Axes, trace: FigureTrace, method: Method, letter: str) -> None:
    times = trace.times_s
    ax.step(
        times, trace.true_commands, where="post", color=TRUTH_COLOUR, lw=2.4, label="ground truth"
    )
    ax.step(
        times,
        trace.predicted_commands[method],
        where="post",
        color=PREDICTION_COLOUR,
        lw=1.2,
        label="predicted",
    )
    if method == "dssm-partial" and trace.update_ticks:
        updates = times[np.asarray(trace.update_ticks, dtype=np.int64)]
        ax.vlines(updates, -0.32, -0.12, color="black", lw=1.0, label="oracle update")
    ax.set_ylim(-0.38, 1.3)
    ax.set_yticks([0, 1], ["close\n(extend tendon)", "open\n(retract tendon)"], fontsize=9)
    accuracy = 100 * trace.accuracies[method]
    ax.set_title(
        f"({letter}) {DISPLAY_NAMES[method]}: motor-command accuracy {accuracy:.1f} %",
        loc="left",
        fontsize=11,
    )
    ax.set_xlim(times[0], times[-1])


def _confidence_panel(ax: Axes, trace: FigureTrace, intent: Intent, letter: str) -> None:
    _, start, end = trace.conditions[-1]
    times = trace.times_s
    shown = (times >= start) & (times < end)
    ax.step(
        times[shown],
        (trace.true_intents[shown] == intent).astype(float),
        where="post",
        color=TRUTH_COLOUR,
        lw=2.0,
        label=f"ground truth is {intent.name.lower()}",
    )
    ax.plot(
        times[shown],
        trace.confidences[int(intent), shown],
        color=CLASS_COLOURS[intent],
        lw=1.2,
        label=f"confidence in {intent.name.lower()}",
    )
    ax.axhline(trace.thresholds[int(intent)], color="grey", ls="--", lw=1.0, label="threshold")
    ax.set_ylim(-0.05, 1.45)  # room for the legend above the lines
    ax.set_yticks([0.0, 0.5, 1.0])
    ax.set_xlim(start, end)
    ax.set_ylabel("confidence", fontsize=9)
    ax.set_title(
        f"({letter}) DSSM-partial, {intent.name.lower()}: ensemble confidence on "
        f"the third condition ({trace.conditions[-1][0]})",
        loc="left",
        fontsize=11,
    )
    ax.legend(loc="upper right", fontsize=8, ncols=3, framealpha=0.9)


def figure_3(trace: FigureTrace) -> Figure:
    """The figure for ``trace`` (about 1300 × 1500 px at 100 dpi)."""
    figure = Figure(figsize=(13, 15), layout="constrained")
    FigureCanvasAgg(figure)
    grid = figure.add_gridspec(9, 1, height_ratios=[0.3, 1, 1, 1, 1, 0.05, 0.95, 0.95, 0.95])
    strip = figure.add_subplot(grid[0])
    commands = [figure.add_subplot(grid[i], sharex=strip) for i in (1, 2, 3, 4)]
    _condition_strip(strip, trace)
    methods = [m for m in METHODS if m in trace.predicted_commands]
    for i, (ax, method) in enumerate(zip(commands, methods, strict=True)):
        _shade_conditions(ax, trace)
        _command_panel(ax, trace, method, LETTERS[i])
    commands[-1].set_xlabel("time (s)")
    handles, labels = commands[-1].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside upper right", ncols=3, fontsize=10)
    for i, intent in enumerate(Intent):
        ax = figure.add_subplot(grid[6 + i])
        _confidence_panel(ax, trace, intent, LETTERS[4 + i])
        if i == 2:
            ax.set_xlabel("time (s)")
    # Left-aligned and short, so that the legend fits beside it on the right.
    figure.suptitle(
        f"Synthetic subject {trace.subject}, test recording {trace.test}, "
        f"ensemble seed {trace.seed}",
        x=0.01,
        ha="left",
        fontsize=13,
    )
    return figure


def write_figure_3(trace: FigureTrace, path: Path, *, dpi: int = 100) -> None:
    """Render ``figure_3(trace)`` as a PNG at ``path``."""
    figure_3(trace).savefig(path, dpi=dpi, format="png")
