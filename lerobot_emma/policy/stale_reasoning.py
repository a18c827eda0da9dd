"""Training on reasoning written a few steps earlier (`--policy.stale_reasoning_prob`, `_max_steps`,
`_scopes`), so that the refresh modes that reuse it keep their success.

At inference `every_n_steps` feeds back the high-level reasoning of a frame up to N steps old and
generates the rest, and `background` acts on all of a reasoning 24 or more steps old, after the action
marker alone before its first answer (`refresh.py`). A policy trained only on reasoning written for the
very frame it acts on has never seen either. With probability `prob`, a training sample is made the way a
reuse makes it:

1. k is drawn uniformly from 1..K and a reuse scope from `scopes`;
2. the target the dataset writes for the frame k steps back (its reasoning columns, this frame's actions)
   is cut where that reuse cuts a generation (`refresh.reasoning_prefix`, the very function inference
   uses): the kept part is fed as input, its labels masked;
3. this frame's own target from the same cut on is trained: the MOVEMENT and the actions for `high_level`,
   the actions alone for `all_reasoning`.

With `age_cap` (`--policy.stale_reasoning_age_input`), the kept part is preceded by ` AGE: k;` (k the
frames between the two, capped at `age_cap`), as every reuse at inference is (`refresh.Reasoner.aged`).

Before the episode's first frame there is no reasoning: an `all_reasoning` sample then keeps the action
marker alone, as `background` acts before its first answer; a `high_level` one takes the first frame's
reasoning (`every_n_steps` always starts from a full generation), whose age is then the frames since
the episode's start. A scope that keeps nothing (the
ablations without the high-level blocks) leaves the sample as it is. The other samples are unchanged, and
with K = 0 or prob = 0 nothing is drawn, so training is bit for bit as without the option.

The earlier frames come from the training dataset itself: `ReasoningHistory` reads its reasoning columns
(text, no images) once, when `lerobot-train` builds the preprocessor (`make_emma_pre_post_processors`).
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_emma import schema
from lerobot_emma.reasoning.targets import reasoning_age_ids

# The columns a sample's reasoning is written from, per format (its prompt, gripper and actions are its
# own frame's).
REASONING_COLUMNS = {
    "emma_x": (
        schema.SUBTASK,
        schema.REASON,
        schema.MOTION_PLAN,
        schema.LOOKAHEAD_GRIPPER_PX,
        schema.VERBATIM_REASONING,
    ),
    "ecot": schema.ECOT_COLUMNS,
}
NO_REASONING = None  # `ReasoningHistory.earlier` before an episode's first frame


class ReasoningHistory:
    """The reasoning columns of every frame of a LeRobot dataset, by the frame's absolute `index`, kept as
    Arrow columns (about the text's own size in memory)."""

    def __init__(self, index: Sequence[int], episode: Sequence[int], columns: dict[str, Any]) -> None:
        import pyarrow as pa

        index, episode = np.asarray(index, dtype=np.int64), np.asarray(episode, dtype=np.int64)
        if len(np.unique(index)) != len(index):
            raise ValueError("the dataset's `index` column repeats a frame index")
        order = np.argsort(index, kind="stable")
        self._index, self._episode = index[order], episode[order]
        self._columns = {name: pa.array(values).take(pa.array(order)) for name, values in columns.items()}
        # the row of each episode's first frame, for every row
        first = np.r_[True, self._episode[1:] != self._episode[:-1]]
        self._start = np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))

    @classmethod
    def from_dataset(cls, root: str | Path, cot_format: str) -> ReasoningHistory:
        """Read `<root>/data/**/*.parquet` (LeRobotDataset v3), only the columns `cot_format`'s reasoning
        is written from."""
        import pyarrow.dataset as pads

        data = Path(root) / "data"
        if not data.is_dir():
            raise FileNotFoundError(f"stale reasoning reads the training dataset's frames: no {data}")
        dataset = pads.dataset(data, format="parquet")
        present = [c for c in REASONING_COLUMNS[cot_format] if c in dataset.schema.names]
        table = dataset.to_table(columns=["index", "episode_index", *present])
        return cls(
            table.column("index").to_numpy(),
            table.column("episode_index").to_numpy(),
            {name: table.column(name).combine_chunks() for name in present},
        )

    def __len__(self) -> int:
        return len(self._index)

    @property
    def nbytes(self) -> int:
        return sum(column.nbytes for column in self._columns.values()) + 3 * self._index.nbytes

    def earlier(self, index: int, steps: int, clamp: bool) -> dict[str, Any] | None:
        """The reasoning columns of the frame `steps` before frame `index` in its episode. Before the
        episode's first frame: that first frame's (`clamp`), else `NO_REASONING`."""
        row = self._row(index)
        back = row - steps
        if back < self._start[row]:
            if not clamp:
                return NO_REASONING
            back = int(self._start[row])
        return {name: values[back].as_py() for name, values in self._columns.items()}

    def since_start(self, index: int) -> int:
        """Frames between the episode's first frame and frame `index` (0 on the first)."""
        row = self._row(index)
        return row - int(self._start[row])

    def _row(self, index: int) -> int:
        row = int(np.searchsorted(self._index, index))
        if row >= len(self._index) or self._index[row] != index:
            raise KeyError(f"frame index {index} is not in the reasoning history ({len(self)} frames)")
        return row


@dataclass
class StaleReasoning:
    """The option as the preprocessor applies it: how often, how far back, which reuses, from where."""

    prob: float
    max_steps: int
    scopes: tuple[str, ...]
    history: ReasoningHistory
    age_cap: int = 0  # write the kept reasoning's age, capped here (`age_ids`); 0 = never

    def draw(self) -> tuple[int, str]:
        """(k, scope) for one sample; k = 0: the sample stays fresh. Python's `random`, which LeRobot's
        `set_seed` seeds, so the model's own random streams are untouched."""
        if not self.max_steps or not self.prob or random.random() >= self.prob:
            return 0, ""
        return random.randint(1, self.max_steps), random.choice(self.scopes)


def age_ids(tokenizer: Any, age: int | None, cap: int) -> list[int]:
    """The ids written before a reasoning `age` steps old: ` AGE: min(age, cap);`, or none when it is
    fresh (age 0), there is none (None) or `cap` is 0 (the option off)."""
    if not cap or not age:
        return []
    return reasoning_age_ids(tokenizer, min(age, cap))
