"""The segment plot: 3-D end-effector path coloured by segment above a timeline of gripper and actions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_emma.labels import binarize_gripper
from lerobot_emma.viz.episode import EpisodeView
from lerobot_emma.viz.overlay import segment_colour


def _rgb(segment: int) -> tuple[float, float, float]:
    return tuple(c / 255 for c in segment_colour(segment))


def segment_plot(view: EpisodeView, out: Path) -> Path:
    """Write the plot as PNG: path in 3-D (look-ahead targets starred), gripper, translation, rotation."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    figure = plt.figure(figsize=(8, 10), constrained_layout=True)
    grid = figure.add_gridspec(5, 1, height_ratios=[3, 1, 1, 1, 0.1])
    path = figure.add_subplot(grid[0], projection="3d")
    xyz = view.states[:, :3] * 1000  # mm
    segments = view.segment_ids
    for segment in np.unique(segments):
        rows = np.flatnonzero(segments == segment)
        span = np.r_[rows, rows[-1] + 1] if rows[-1] + 1 < len(view) else rows  # join to the next segment
        path.plot(*xyz[span].T, color=_rgb(segment), lw=2, label=f"segment {segment + 1}")
        path.scatter(*xyz[rows].T, color=_rgb(segment), s=12)
    targets = np.unique(view.lookahead[view.lookahead < len(view)])  # a target past the end is not drawn
    path.scatter(*xyz[targets].T, marker="*", s=160, color="black", label="look-ahead targets")
    path.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)", title=view.task)
    path.legend(loc="upper left", fontsize="small")

    t = np.arange(len(view))
    gripper, translation, rotation = (figure.add_subplot(grid[i]) for i in (1, 2, 3))
    gripper.plot(t, view.states[:, 6], label="gripper state")
    gripper.step(
        t, binarize_gripper(view.actions[:, 6]), where="mid", ls="--", label="gripper command (binarised)"
    )
    for axis, dims, names, unit in (
        (translation, slice(0, 3), ("dx", "dy", "dz"), "m"),
        (rotation, slice(3, 6), ("droll", "dpitch", "dyaw"), "rad"),
    ):
        for values, name in zip(view.actions[:, dims].T, names, strict=True):
            axis.plot(t, values, label=name)
        axis.set_ylabel(f"action ({unit})")
    for axis in (gripper, translation, rotation):
        for start in view.segment_starts[1:]:
            axis.axvline(start - 0.5, color="grey", lw=0.8)
        for segment in np.unique(segments):
            rows = np.flatnonzero(segments == segment)
            axis.axvspan(rows[0] - 0.5, rows[-1] + 0.5, color=_rgb(segment), alpha=0.12, lw=0)
        axis.legend(loc="upper right", fontsize="x-small", ncol=3)
    gripper.set_ylabel("gripper (1 = open)")
    rotation.set_xlabel("frame")
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out
