"""`lerobot-eval --env.type=simpler_bridge` finds the env through the plugin and drives a tiny Emma policy."""

from __future__ import annotations

import json
from pathlib import Path

import av
from lerobot.envs.factory import make_env
from lerobot.envs.utils import preprocess_observation
from policy_fixtures import run_module

from lerobot_emma.envs import SimplerBridgeEnvConfig

EVAL_STEPS = 2


def test_lerobot_builds_the_env_from_the_config(sim_ready):
    """LeRobot's generic `make_env` path (gym id + kwargs) gives the keys the Emma policy reads."""
    envs = make_env(SimplerBridgeEnvConfig(task="PutCarrotOnPlateInScene-v1", episode_length=EVAL_STEPS))
    vector_env = envs["simpler_bridge"][0]
    try:
        observation, _ = vector_env.reset(seed=[1000])
        assert vector_env.call("_max_episode_steps") == (EVAL_STEPS,)
        assert vector_env.call("task_description") == ("put carrot on plate",)
        batch = preprocess_observation(observation)
    finally:
        vector_env.close()
    assert batch["observation.images.image_0"].shape == (1, 3, 256, 256)
    assert batch["observation.state"].shape == (1, 7)
    assert batch["observation.emma.gripper_px"].shape == (1, 2)


EVAL_FLAGS = [
    "--policy.device=cpu",
    "--env.type=simpler_bridge",
    "--env.task=put_carrot_on_plate",
    f"--env.episode_length={EVAL_STEPS}",
    "--eval.n_episodes=1",
]


def test_lerobot_eval_runs_an_episode_and_writes_a_video(
    tiny_checkpoint: Path, shared_dir: Path, tmp_path: Path
):
    output = tmp_path / "eval"
    flags = [f"--policy.path={tiny_checkpoint}", *EVAL_FLAGS, f"--output_dir={output}"]
    flags += ["--eval.batch_size=1", "--eval.use_async_envs=false"]
    flags += [
        "--policy.reasoning_refresh=until_segment_end",
        "--policy.reuse_scope=all_reasoning",
    ]  # README's
    run_module("lerobot.scripts.lerobot_eval", flags, shared_dir, tmp_path)  # what `lerobot-eval` runs
    info = json.loads((output / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    videos = list((output / "videos").rglob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_emma_viz_rollout_draws_every_step(tiny_checkpoint: Path, shared_dir: Path, tmp_path: Path):
    output = tmp_path / "viz"
    args = ["rollout", f"--policy.path={tiny_checkpoint}", *EVAL_FLAGS, f"--output_dir={output}"]
    args.append("--size=256")
    run_module("lerobot_emma.viz.cli", args, shared_dir, tmp_path)
    info = json.loads((output / "rollout_info.json").read_text())
    episode = info["episodes"][0]
    assert info["n_episodes"] == 1 and episode["steps"] == EVAL_STEPS and not episode["success"]
    assert len(episode["reasoning"]) == len(episode["actions"]) == EVAL_STEPS
    with av.open(str(output / episode["video"])) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == EVAL_STEPS and frames[0].shape[1] == 256


def test_lerobot_eval_with_background_reasoning_on_a_batch_of_two(
    tiny_checkpoint: Path, shared_dir: Path, tmp_path: Path
):
    """`--policy.reasoning_refresh=background` through `lerobot-eval`, two envs at once, long enough for
    the random-weight answers (32 ids, 8 a step) to end, be dropped and start again."""
    output = tmp_path / "eval"
    flags = [f"--policy.path={tiny_checkpoint}", *EVAL_FLAGS[:-2], f"--output_dir={output}"]
    flags += ["--env.episode_length=6", "--eval.n_episodes=2", "--eval.batch_size=2"]
    flags += ["--eval.use_async_envs=false", "--policy.reasoning_refresh=background"]
    flags.append("--policy.background_tokens_per_step=8")
    run_module("lerobot.scripts.lerobot_eval", flags, shared_dir, tmp_path)
    info = json.loads((output / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
