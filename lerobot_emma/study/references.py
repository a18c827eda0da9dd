"""Stage 2: the reference rows, the scripted expert and the expert acting on the policy's action grid
(what a policy that predicts every demonstrated action could do), on the same layouts as the policies."""

from __future__ import annotations

import json

from lerobot_emma.envs.recorder import ExpertActor, rollout
from lerobot_emma.study.common import Study, layouts_label
from lerobot_emma.study.grid import PolicyGrid, QuantisedExpert
from lerobot_emma.utils.progress import progress


def references(study: Study, layout_ids: list[int]) -> dict[str, dict[int, bool]]:
    """Reference name -> layout -> success, cached under `<out>/references/`."""
    cached = study.out / "references" / f"{layouts_label(layout_ids).replace(',', '_')}.json"
    if cached.exists():
        return {k: {int(s): v for s, v in d.items()} for k, d in json.loads(cached.read_text()).items()}
    from lerobot_emma.envs import SimplerBridgeEnvConfig
    from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv

    a = study.args
    env_cfg = SimplerBridgeEnvConfig(task=a.task, episode_length=a.episode_length or None)
    env = SimplerBridgeEnv(**env_cfg.env_kwargs)
    quantised = QuantisedExpert(PolicyGrid.from_dataset(study.demos, a.n_action_bins, a.action_normalization))
    tokens = f"expert, {a.action_normalization} + {a.n_action_bins}-bin tokens"
    result: dict[str, dict[int, bool]] = {"expert": {}, tokens: {}}
    try:
        for seed in progress(layout_ids, desc="reference rollouts", unit="layout"):
            result["expert"][seed] = rollout(env, ExpertActor(), seed, env_cfg.episode_length).success
            result[tokens][seed] = rollout(env, quantised, seed, env_cfg.episode_length).success
    finally:
        env.close()
    cached.parent.mkdir(parents=True, exist_ok=True)
    cached.write_text(json.dumps(result))
    return result
