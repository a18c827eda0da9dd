"""Batched `lerobot-eval` on simpler_bridge: a finished sub-env holds still, so a batch of envs gives the
same per-layout success as one env at a time, and simulates nothing after its episode ends."""

from __future__ import annotations

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.scripts.lerobot_eval import eval_policy

from lerobot_emma.envs import SimplerBridgeEnvConfig
from lerobot_emma.envs.expert import BridgeExpert, expert_config
from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv
from lerobot_emma.policy.configuration_emma import EmmaConfig

LAYOUTS = 2
REAL_STEP = SimplerBridgeEnv.step


class ExpertPolicy(PreTrainedPolicy):
    """The scripted expert behind the interface LeRobot's rollout drives (`reset`, `select_action`): it
    reads each sub-env's privileged state itself. A stand-in for a policy that acts well."""

    config_class = EmmaConfig
    name = "scripted_expert"

    def __init__(self, vector_env) -> None:
        super().__init__(EmmaConfig(device="cpu"))
        self.envs = [sub.unwrapped for sub in vector_env.envs]
        self.experts: list[BridgeExpert] = []

    def reset(self) -> None:
        self.experts = []

    def select_action(self, batch: dict) -> torch.Tensor:
        if not self.experts:
            self.experts = [BridgeExpert(expert_config(env.env_id)) for env in self.envs]
            for expert, env in zip(self.experts, self.envs, strict=True):
                expert.reset(env.state(), env.objects())
        actions = [e.act(env.state(), env.objects()) for e, env in zip(self.experts, self.envs, strict=True)]
        return torch.as_tensor(np.stack(actions))

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        return self.select_action(batch)[:, None]

    def forward(self, batch: dict) -> tuple:
        raise NotImplementedError("the scripted expert is not trained")

    def get_optim_params(self) -> list:
        return []


def _evaluate(batch_size: int, monkeypatch) -> tuple[list[bool], dict[int, int]]:
    """Per-episode success over layouts 0..LAYOUTS-1, and the physics steps each layout got."""
    simulated: dict[int, int] = {}

    def counting_step(self, action):
        simulated[self.episode_id] = simulated.get(self.episode_id, 0) + 1
        return REAL_STEP(self, action)

    monkeypatch.setattr(SimplerBridgeEnv, "step", counting_step)
    config = SimplerBridgeEnvConfig(task="put_carrot_on_plate")
    vector_env = config.create_envs(n_envs=batch_size)["simpler_bridge"][0]
    identity = PolicyProcessorPipeline(steps=[])
    actions = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    try:
        info = eval_policy(
            vector_env,
            ExpertPolicy(vector_env),
            identity,
            identity,
            identity,
            actions,
            n_episodes=LAYOUTS,
            start_seed=0,
        )
    finally:
        vector_env.close()
    return [episode["success"] for episode in info["per_episode"]], simulated


def test_batched_eval_matches_one_env_at_a_time_and_holds_finished_envs_still(sim_ready, monkeypatch):
    alone, alone_steps = _evaluate(1, monkeypatch)
    batched, batched_steps = _evaluate(LAYOUTS, monkeypatch)
    assert alone == batched == [True] * LAYOUTS
    # each layout was simulated for exactly its own episode: the one that finished first held still (no
    # physics step, no autoreset onto the next layout) while the other one went on
    assert batched_steps == alone_steps
    assert set(batched_steps) == set(range(LAYOUTS))
    assert len(set(alone_steps.values())) > 1  # the layouts' episodes differ in length: a real wait
