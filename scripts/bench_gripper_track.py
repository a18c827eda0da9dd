"""Benchmark: ECoT's gripper track against our projection fit, on the real BridgeV2 sample's motions.

    python scripts/bench_gripper_track.py [--cameras 20] [--no-record]

Bridge has no camera calibration, and no detector weights can be downloaded here, so the detections are
made from a known camera: the 25 real episodes' end-effector positions imaged by random pinhole cameras
placed as Bridge's are (`lerobot_emma.gripper.synthetic`), with 0.5 px noise, 20 % outliers anywhere in
the frame and 20 % missed frames. Each method's track is compared with the true pixels (the error) and
with ECoT's track (the difference users see between a dataset built one way and the other). Rewrites the
`bench_gripper_track` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys

import numpy as np
from benchlib import machine, publish

from lerobot_emma.bridge import iter_rlds_candidates
from lerobot_emma.episode import Episode
from lerobot_emma.gripper import GripperLocatorConfig, locate_grippers
from lerobot_emma.gripper.synthetic import IMAGE_SIZE, corrupt, perspective_camera, visible_camera
from lerobot_emma.labels.synthetic import synthetic_trajectories
from lerobot_emma.utils.paths import bridge_rlds_sample_dir

METHODS = {
    "ecot (the default)": GripperLocatorConfig(method="ecot"),
    "projection, dlt, per episode (its default)": GripperLocatorConfig(
        method="projection", fit_scope="episode"
    ),
    "projection, dlt, scene": GripperLocatorConfig(method="projection", fit_scope="scene"),
    "projection, affine, per episode": GripperLocatorConfig(
        method="projection", projection="affine", fit_scope="episode"
    ),
}


def sample_positions() -> list[np.ndarray]:
    """(T, 3) end-effector positions of the real sample's episodes (10 frames each)."""
    return [
        c.load(False).states[:, :3].astype(np.float64) for c in iter_rlds_candidates(bridge_rlds_sample_dir())
    ]


def bridge_length_positions(count: int = 25) -> list[np.ndarray]:
    """(38, 3) positions of synthetic Bridge-like pick-and-place episodes: Bridge's mean length."""
    return [t.states[:, :3].astype(np.float64) for t in synthetic_trajectories(count, 38, seed=0)]


def tracks(xyzs: list[np.ndarray], detections: list[np.ndarray], config: GripperLocatorConfig) -> np.ndarray:
    """(N, 2) pixels of every frame of every episode by `config`, NaN where unknown."""
    episodes = []
    for i, xyz in enumerate(xyzs):
        states = np.zeros((len(xyz), 7), np.float32)
        states[:, :3] = xyz
        episodes.append(Episode("pick", states, np.zeros_like(states), source="bench", episode_id=i))
    config.image_hw = (IMAGE_SIZE, IMAGE_SIZE)
    found = [d / IMAGE_SIZE for d in detections]
    return (
        np.concatenate([t.pixels for t in locate_grippers(episodes, config=config, detections=found)])
        * IMAGE_SIZE
    )


def summary(name: str, error: np.ndarray, difference: np.ndarray) -> str:
    known = np.isfinite(error)
    e = error[known]
    d = difference[np.isfinite(difference)]
    stats = [np.median(e), e.mean(), np.quantile(e, 0.95)] if len(e) else []
    cells = [f"{100 * known.mean():.1f} %", *(f"{v:.2f}" for v in stats)] + ["-"] * (3 - len(stats))
    cells.append(f"{np.median(d):.2f} / {np.quantile(d, 0.95):.2f}" if len(d) else "-")
    return f"| {name} | " + " | ".join(cells) + " |"


def compare(xyzs: list[np.ndarray], cameras: int) -> list[str]:
    """One table row per method over `cameras` random cameras looking at the episodes `xyzs`."""
    errors: dict[str, list[np.ndarray]] = {name: [] for name in METHODS}
    pixels: dict[str, list[np.ndarray]] = {name: [] for name in METHODS}
    for seed in range(cameras):
        rng = np.random.default_rng(seed)
        _, truths = visible_camera(rng, perspective_camera, xyzs)
        detections = [corrupt(rng, truth, noise_px=0.5, outliers=0.2, missing=0.2) for truth in truths]
        truth = np.concatenate(truths)
        for name, config in METHODS.items():
            track = tracks(xyzs, detections, config)
            pixels[name].append(track)
            errors[name].append(np.linalg.norm(track - truth, axis=1))
    ecot = np.concatenate(pixels["ecot (the default)"])
    return [
        summary(
            name, np.concatenate(errors[name]), np.linalg.norm(np.concatenate(pixels[name]) - ecot, axis=1)
        )
        for name in METHODS
    ]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cameras", type=int, default=20, help="random cameras, each over all 25 episodes")
    parser.add_argument(
        "--no-record", action="store_true", help="print only, do not rewrite docs/benchmarks.md"
    )
    args = parser.parse_args()
    command = " ".join(["python scripts/bench_gripper_track.py", *sys.argv[1:]])
    header = [
        "| method | frames known | median error | mean error | p95 error | vs ECoT's track |",
        "|---|---|---|---|---|---|",
    ]
    section = "\n".join(
        [
            "## Gripper tracks: ECoT's against our projection fit (`scripts/bench_gripper_track.py`)",
            "",
            f"{dt.date.today()}, {machine()}; `{command}`.",
            f"Episodes imaged by {args.cameras} random Bridge-like pinhole cameras on the 256-px frame; "
            "detections with 0.5 px noise, 20 % outliers anywhere in the frame, 20 % missed frames (no "
            "detector weights here, and Bridge has no calibration, so the truth comes from known cameras). "
            "Errors in px against the true pixel, over the frames a method knows; the last column is the "
            "distance to ECoT's track (median / p95).",
            "",
            "**The real sample's motions**: its 25 episodes, 10 frames each.",
            "",
            *header,
            *compare(sample_positions(), args.cameras),
            "",
            "**Bridge's length**: 25 synthetic pick-and-place episodes of 38 frames (Bridge's mean).",
            "",
            *header,
            *compare(bridge_length_positions(), args.cameras),
        ]
    )
    publish(section, "bench_gripper_track", record=not args.no_record)


if __name__ == "__main__":
    main()
