"""Release-format files for the real BridgeV2 sample, written from the schemas in the reference notes
(`../shared/reference/emma_x.md` §1-3, §6; `ecot.md` §1-4), not by the code under test.

`ReleaseFiles.write` makes, for the 25 sample episodes, Emma-X-GCOT's three sample sets and ECoT's features
file, with: one input episode the releases lack, one trajectory the input lacks, one episode whose samples
stop short, an off-grid look-ahead pixel, unicode in a reason and an `@` in one of ECoT's values. The
expected values of every frame are kept beside them, and `release_training_ids` / `ecot_training_ids`
assemble the training ids as the releases' own loaders do.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_emma.bridge import iter_rlds_candidates

TAGS = ("single_policy", "multiple_policy", "aug_multiple_policy")
USER = (
    "What action should the robot take to achieve the instruction\nINSTRUCTION: \n{instruction}\n"
    "CURRENT GRIPPER: {gripper}\n"
)
VICUNA = (
    "A chat between a curious user and an artificial intelligence assistant. "
    "The assistant gives helpful, detailed, and polite answers to the user's questions."
)
BINS = np.linspace(-1, 1, 256)
MISSING_EPISODE, SHORT_EPISODE, OFF_GRID_EPISODE, UNICODE_EPISODE, AT_EPISODE = 3, 5, 7, 9, 11
EXTRA_TRAJECTORY = "/nfs/elsewhere/out.npy|0"
UNICODE_REASON = "Le bol 🥣 est à gauche — il faut l'atteindre d'abord."
AT_VALUE = "email a@b.c @ noon"


def _movement(delta: np.ndarray) -> str:
    """Emma-X's `describe_move` wording (emma_x.md §3) for a 7-D delta."""
    words = [("move backward", "move forward"), ("move right", "move left"), ("move downward", "move upward")]
    parts = [
        f"{pair[int(v > 0)]} {abs(round(v * 1000))} steps" for pair, v in zip(words, delta[:3], strict=True)
    ]
    angles = [
        ("roll downward", "roll upward"),
        ("pitch downward", "pitch upward"),
        ("yaw clockwise", "yaw counterclockwise"),
    ]
    parts += [
        f"{pair[int(v > 0)]} {abs(round(np.degrees(v)))} steps"
        for pair, v in zip(angles, delta[3:6], strict=True)
    ]
    parts.append("open gripper" if delta[6] > 0.5 else "close gripper")
    return "; ".join(parts) + ";"


@dataclass
class Episode:
    key: str
    instruction: str
    raw_length: int
    states: np.ndarray
    track: list[list[int]]  # ECoT's 256-grid gripper pixel per raw RLDS step
    segments: list[int]  # per release frame (0..T'-1), from 0
    plan: list[tuple[str, str]]  # per segment: (goal, reason)
    actions: np.ndarray  # (T', 7) normalised actions per release frame


@dataclass
class ReleaseFiles:
    """The files and what each imported frame must hold."""

    root: Path
    episodes: list[Episode] = field(default_factory=list)

    def sample_file(self, tag: str) -> Path:
        return self.root / "Emma-X-GCOT" / "dataset" / tag / "second_version.json"

    @property
    def ecot_file(self) -> Path:
        return self.root / "embodied_features_bridge.json"

    @classmethod
    def write(cls, sample_dir: Path, root: Path) -> ReleaseFiles:
        files = cls(root)
        for number, candidate in enumerate(iter_rlds_candidates(sample_dir)):
            episode = candidate.load(False)
            files.episodes.append(_episode(number, episode.key, episode.instruction, episode.states))
        for tag in TAGS:
            samples = [
                s for n, e in enumerate(files.episodes) if n != MISSING_EPISODE for s in _samples(e, tag, n)
            ]
            samples += _samples(_extra(files.episodes[0]), tag, -1)
            files.sample_file(tag).parent.mkdir(parents=True, exist_ok=True)
            files.sample_file(tag).write_text(json.dumps(samples, indent=4, ensure_ascii=False))
        stats = {"mean": [0.0] * 7, "std": [1.0] * 7, "Q1": [-1.0] * 7, "Q99": [1.0] * 7}
        (files.sample_file("aug_multiple_policy").parent / "dataset_statistics.json").write_text(
            json.dumps(stats)
        )
        ecot: dict[str, dict] = {}
        for n, e in enumerate(files.episodes):
            if n != MISSING_EPISODE:
                file_path, episode_id = e.key.rsplit("|", 1)
                ecot.setdefault(file_path, {})[episode_id] = _ecot_record(e, n)
        files.ecot_file.write_text(json.dumps(ecot, ensure_ascii=False))
        return files

    def expected(self, tag: str) -> dict[str, list[dict]]:
        """Per episode key, the samples of `tag` it was written with (as dicts)."""
        return {
            e.key: _samples(e, tag, n)
            for n, e in enumerate(self.episodes)
            if n not in (MISSING_EPISODE, SHORT_EPISODE)
        }

    def ecot_values(self, key: str, step: int) -> dict[str, str]:
        """ECoT's eight values at `step`, as its loader writes them (ecot.md §1.2, §3.3, §4.2)."""
        number, episode = next((n, e) for n, e in enumerate(self.episodes) if e.key == key)
        reasoning = _ecot_record(episode, number)["reasoning"][str(step)]
        window = [episode.track[min(step + k, len(episode.track) - 1)] for k in range(5)]
        return {
            **reasoning,
            "gripper": str([v for xy in window for v in xy]),
            "bboxes": f"the bowl {[10 + step, 20, 60, 80]}, the towel [100, 110, 250, 240]",
        }


def _episode(number: int, key: str, instruction: str, states: np.ndarray) -> Episode:
    raw = len(states)
    frames = raw - 2
    cut = [0] * 3 + [1] * (frames - 6) + [2] * 3 if number % 2 else [0] * 4 + [1] * (frames - 4)
    track = [[int(60 + 9 * t + number), int(200 - 7 * t)] for t in range(raw)]
    if number == OFF_GRID_EPISODE:
        track = [[-9, -3] if t == frames - 1 else xy for t, xy in enumerate(track)]  # last frame off the grid
    goals = ["reach the object", "grasp it", "place it"]
    reasons = [f"segment {s} of episode {number}" for s in range(3)]
    if number == UNICODE_EPISODE:
        reasons[0] = UNICODE_REASON
    plan = [(goals[s], reasons[s]) for s in range(max(cut) + 1)]
    rng = np.random.default_rng(number)
    actions = np.clip(rng.normal(0, 0.5, (frames, 7)), -1.2, 1.2)
    actions[:, 6] = rng.integers(0, 2, frames)
    return Episode(key, instruction, raw, states, track, cut, plan, actions)


def _extra(episode: Episode) -> Episode:
    return Episode(EXTRA_TRAJECTORY, "fold the towel", episode.raw_length, episode.states, episode.track,
                   episode.segments, episode.plan, episode.actions)  # fmt: skip


def _samples(e: Episode, tag: str, number: int) -> list[dict]:
    """The release's samples of one episode (emma_x.md §2-3, §6): frame i is RLDS step i + 1."""
    frames = len(e.segments)
    starts = [t for t in range(frames) if t == 0 or e.segments[t] != e.segments[t - 1]]
    states = e.states[1:-1]  # the release's frames
    samples = []
    indices = starts if tag == "multiple_policy" else range(frames - 1)
    if number == SHORT_EPISODE:
        indices = list(indices)[:-2]
    for i in indices:
        segment = e.segments[i]
        following = [t for t in starts if t > i]
        target = i + 1 if tag == "single_policy" else (following[0] if following else frames - 1)
        delta = np.concatenate(
            [states[target, :3] - states[i, :3], states[target, 3:6], [e.actions[target, 6]]]
        )
        goal, reason = e.plan[segment]
        samples.append(
            {
                "current_image_path": f"{e.key}/im_{i}.jpg",
                "user": USER.format(instruction=e.instruction, gripper=_grid(e.track[i])),
                "assistant_reason_level": f"REASONING: {reason}\nSUBTASK: {goal}\n",
                "assistant_position_level": f"NEXT GRIPPER: {_grid(e.track[target])}\n",
                "assistant_movement_level": f"MOVEMENT:\n{_movement(delta)}\n",
                "assistant_action_policy": e.actions[i:target].tolist(),
                "delta_full_state": delta.tolist(),
                "delta_full_state_norm": [0.0] * 7,
            }
        )
    return samples


def _grid(xy: list[int]) -> list[int]:
    """ECoT's 256-grid pixel on Emma-X's 224 grid, as the release converts it."""
    return [int(xy[0] * 224 / 256), int(xy[1] * 224 / 256)]


def _ecot_record(e: Episode, number: int) -> dict:
    reasoning = {}
    for step in range(e.raw_length):
        move_reason = AT_VALUE if number == AT_EPISODE and step == 2 else f"the arm must move at step {step}"
        reasoning[str(step)] = {
            "task": f"  {e.instruction.lower()} ",  # unstripped, as ECoT's LLM answered
            "plan": "reach, grasp, place",
            "subtask": f"subtask at {step}",
            "subtask_reason": f"why at {step}",
            "move": "move forward left",
            "move_reason": move_reason,
        }
    bboxes = [
        [[0.9, "the bowl", [10 + s, 20, 60, 80]], [0.5, "the towel", [100, 110, 250, 240]]]
        for s in range(e.raw_length)
    ]
    return {
        "reasoning": reasoning,
        "features": {
            "gripper_position": e.track,
            "bboxes": bboxes,
            "move_primitive": ["stop"] * e.raw_length,
        },
        "metadata": {"episode_id": e.key.rsplit("|", 1)[1], "n_steps": e.raw_length},
    }


def release_training_ids(tokenizer, sample: dict) -> list[int]:
    """The ids Emma-X's `FastDatasetDiscrete` trains on for `sample` (`pred_all`, emma_x.md §1-2, §7):
    its action tokenizer's text of each group joined by `;`, the turns stripped, wrapped by Prismatic's
    `PurePromptBuilder`, tokenised as one string."""
    groups = [
        tokenizer.decode([int(i) for i in 32000 - np.digitize(np.clip(a, -1, 1), BINS)])
        for a in sample["assistant_action_policy"]
    ]
    answer = (
        sample["assistant_reason_level"] + "\n" + sample["assistant_position_level"] + "\n"
        + sample["assistant_movement_level"] + "\n" + "POLICIES:\n" + ";".join(groups) + "\n"
    )  # fmt: skip
    return tokenizer(f"In: {sample['user'].strip()}\nOut: {answer.strip()}</s>")["input_ids"]


def ecot_training_ids(
    tokenizer, instruction: str, values: dict[str, str], action_ids: list[int]
) -> list[int]:
    """The ids ECoT trains on (ecot.md §1.2-1.4): `TAG@value@...` split back into `TAG value` pairs joined
    by spaces, the Vicuna turns, `{reasoning} ACTION: {action text}`."""
    tags = [
        ("TASK:", "task"), ("PLAN:", "plan"), ("VISIBLE OBJECTS:", "bboxes"),
        ("SUBTASK REASONING:", "subtask_reason"), ("SUBTASK:", "subtask"), ("MOVE REASONING:", "move_reason"),
        ("MOVE:", "move"), ("GRIPPER POSITION:", "gripper"),
    ]  # fmt: skip
    joined = "@".join(f"{tag}@{values[key]}" for tag, key in tags)
    parts = joined.split("@")
    reasoning = " ".join(f"{parts[i]} {parts[i + 1]}" for i in range(0, len(parts), 2))
    answer = f"{reasoning} ACTION: {tokenizer.decode(action_ids)}".strip()
    return tokenizer(
        f"{VICUNA} USER: What action should the robot take to {instruction.lower()}? ASSISTANT: {answer}</s>"
    )["input_ids"]
