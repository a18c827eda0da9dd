"""The scripted expert solves a carrot layout acting only through Bridge 7-D actions."""

from __future__ import annotations

import numpy as np

from lerobot_emma.envs.expert import PHASES
from lerobot_emma.envs.recorder import ExpertActor, rollout


def test_expert_solves_a_carrot_layout(carrot_env):
    result = rollout(carrot_env, ExpertActor(), seed=1, max_steps=60)  # layout 1: the carrot turned 90°
    assert result.success
    phases = result.episode.phases
    assert list(dict.fromkeys(phases)) == list(PHASES[:-1])  # every phase, in order, then done
    grasp, release = phases.index("grasp"), phases.index("release")
    assert result.episode.actions[grasp, 6] == 0.0 and result.episode.actions[release, 6] == 1.0
    assert len(result.episode) < 50


def test_expert_recovers_from_injected_noise_and_records_clean_labels(carrot_env):
    """DART-style noise on the executed moves: the expert still succeeds, and the recorded labels are its
    own clean actions, not what was executed."""
    actor = ExpertActor(noise_std=0.005, noise_seed=26)
    executed: list[np.ndarray] = []
    clean_executed = actor.executed
    actor.executed = lambda action: executed.append(clean_executed(action)) or executed[-1]
    result = rollout(carrot_env, actor, seed=26, max_steps=60)
    assert result.success
    labels, sent = result.episode.actions, np.stack(executed)[: len(result.episode)]
    np.testing.assert_array_equal(labels[:, 3:], sent[:, 3:])  # rotation and gripper untouched
    noise = sent[:, :3] - labels[:, :3]
    assert 0.002 < noise.std() < 0.008
