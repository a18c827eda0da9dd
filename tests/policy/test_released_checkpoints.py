"""Released checkpoints run as their authors run them: `emma-export-base --policy.preset=...` on a tiny random
model in the HF OpenVLA layout with a `norm_stats` entry; the action `lerobot-eval`'s path produces equals
OpenVLA's `predict_action` (`generate_action_ids` -> bin centres -> its formula) bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from fake_bridge_env import TASK, make_vector_env
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_pre_post_processors
from policy_fixtures import write_released_checkpoint

from lerobot_emma.model import generate_action_ids
from lerobot_emma.model.eval_images import eval_image
from lerobot_emma.policy import export_base
from lerobot_emma.policy.configuration_emma import RELEASE_PRESETS, EmmaConfig
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import INPUT_IDS, PIXEL_VALUES, PROMPT_LENGTH
from lerobot_emma.reasoning import ActionTokenizer

# Three entries with different masks, as a multi-dataset checkpoint holds them (openvla.md §8).
NORM_STATS = {
    "bridge_orig": {
        "action": {
            "q01": [-0.0287, -0.0417, -0.0261, -0.0809, -0.0929, -0.2072, 0.0],
            "q99": [0.0283, 0.0409, 0.0402, 0.0819, 0.0779, 0.2038, 1.0],
            "mask": [True] * 6 + [False],
        }
    },
    "no_mask": {"action": {"q01": [-1.5] * 7, "q99": [0.5, 1, 2, 3, 4, 5, 6]}},  # mask absent: all dims
    "odd_mask": {
        "action": {
            "q01": [-0.3, -0.2, -0.1, 0.0, -2.0, -1.0, -0.5],
            "q99": [0.3, 0.2, 0.1, 1.0, 2.0, 1.0, 0.5],
            "mask": [True, False, True, True, False, True, False],
        }
    },
}


@pytest.fixture(scope="module")
def released_folder(tmp_path_factory, llama2_tokenizer_model: Path) -> Path:
    folder = tmp_path_factory.mktemp("released") / "openvla-tiny"
    return write_released_checkpoint(folder, llama2_tokenizer_model, NORM_STATS)


def export(folder: Path, output: Path, *flags: str) -> Path:
    args = [f"--backbone={folder}", f"--output_dir={output}", "--policy.dtype=float32", *flags]
    assert export_base.main(args) == 0
    return output


def load_as_lerobot_eval(checkpoint: Path) -> tuple[EmmaPolicy, object, object]:
    """As `lerobot-eval` loads a checkpoint: its config, its saved processors, the env's features."""
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    config.input_features = {"observation.images.image_0": PolicyFeature(FeatureType.VISUAL, (3, 96, 96))}
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    policy = EmmaPolicy.from_pretrained(checkpoint, config=config).eval()
    pre, post = make_pre_post_processors(
        policy_cfg=config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    return policy, pre, post


def observation() -> dict:
    env = make_vector_env(1, "dict")
    try:
        raw, _ = env.reset(seed=3)
    finally:
        env.close()
    return {**preprocess_observation(raw), "task": [TASK]}


def predict_action_reference(policy: EmmaPolicy, batch: dict, stats: dict) -> np.ndarray:
    """OpenVLA's `predict_action` after our prompt and image: 7 constrained action ids, their float64
    bin centres, then `where(mask, 0.5 * (a + 1) * (q99 - q01) + q01, a)` (mask absent: all True)."""
    prompt = batch[INPUT_IDS][0][: int(batch[PROMPT_LENGTH][0])]
    action_tokenizer = ActionTokenizer(vocab_size=policy.model.vocab_size)
    ids = generate_action_ids(policy.model, batch[PIXEL_VALUES], [prompt], action_tokenizer)
    centres = action_tokenizer.decode(ids.numpy())
    q01, q99 = np.asarray(stats["q01"]), np.asarray(stats["q99"])
    mask = np.asarray(stats.get("mask", [True] * 7))
    return np.where(mask, 0.5 * (centres + 1) * (q99 - q01) + q01, centres).astype(np.float32)


@pytest.mark.parametrize("key", sorted(NORM_STATS))
def test_lerobot_evals_action_is_predict_actions_bit_for_bit(released_folder, tmp_path, key):
    checkpoint = export(
        released_folder, tmp_path / "base", "--policy.preset=openvla_release", f"--policy.unnorm_key={key}"
    )
    saved = json.loads((checkpoint / "policy_postprocessor.json").read_text())
    [step] = [s for s in saved["steps"] if s["registry_name"] == "emma_unnormalize_norm_stats"]
    assert step["config"]["unnorm_key"] == key
    policy, pre, post = load_as_lerobot_eval(checkpoint)
    batch = pre(observation())
    with torch.inference_mode():
        action = post(policy.select_action(batch))
    expected = predict_action_reference(policy, batch, NORM_STATS[key]["action"])
    assert action.dtype == torch.float32 and np.array_equal(action.numpy(), expected)


def test_the_emma_x_preset_unnormalises_every_policy_group(released_folder, tmp_path):
    checkpoint = export(released_folder, tmp_path / "base", "--policy.preset=emma_x_release")
    config = PreTrainedConfig.from_pretrained(checkpoint)
    assert (config.cot_format, config.unnorm_key, config.execute_action_chunk) == (
        "emma_x",
        "bridge_orig",
        True,
    )
    assert config.image_transform == "emma_x_robot"
    policy, pre, post = load_as_lerobot_eval(checkpoint)
    with torch.inference_mode():
        action = post(policy.select_action(pre(observation())))
    stats = NORM_STATS["bridge_orig"]["action"]
    assert action.shape == (1, 7) and torch.isfinite(action).all()
    lower, upper = torch.tensor(stats["q01"][:6]), torch.tensor(stats["q99"][:6])
    assert ((action[0, :6] >= lower) & (action[0, :6] <= upper)).all()  # in the checkpoint's units


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--policy.preset=openvla_release", "--policy.unnorm_key=bridge"], "not in norm_stats; choose from"),
        (["--policy.action_statistics=checkpoint"], "norm_stats has 3 datasets; pick unnorm_key from"),
        (["--policy.preset=made_up"], "preset must be one of"),
        (["--policy.image_transform=bicubic"], "image_transform must be one of"),
    ],
)
def test_a_wrong_key_or_preset_is_a_message_naming_the_choices(released_folder, tmp_path, flags, message):
    with pytest.raises(SystemExit) as exit_info:
        export_base.main([f"--backbone={released_folder}", f"--output_dir={tmp_path / 'out'}", *flags])
    assert message in str(exit_info.value.code)
    if "choose from" in message or "pick" in message:
        assert "bridge_orig" in str(exit_info.value.code) and "odd_mask" in str(exit_info.value.code)


def test_a_checkpoint_without_norm_stats_is_a_message(tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        export_base.main(
            ["--backbone=tiny", f"--output_dir={tmp_path / 'out'}", "--policy.action_statistics=checkpoint"]
        )
    assert "has no norm_stats" in str(exit_info.value.code)


def test_a_preset_sets_only_the_fields_left_at_their_defaults(caplog):
    config = EmmaConfig(backbone="tiny", preset="openvla_release", max_new_tokens=9, device="cpu")
    assert config.max_new_tokens == 9 and "overrides preset openvla_release" in caplog.text
    expected = {k: v for k, v in RELEASE_PRESETS["openvla_release"].items() if k != "max_new_tokens"}
    assert {k: getattr(config, k) for k in expected} == expected
    assert EmmaConfig(backbone="tiny", device="cpu").image_transform == "none"


def test_the_eval_image_paths():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    for name in ("openvla_simpler", "openvla_robot", "emma_x_robot", "openvla_libero"):
        image = eval_image(frame, name)
        assert image.shape == (224, 224, 3) and image.dtype == np.uint8
    assert eval_image(frame, "none") is frame
    flat = np.full((256, 256, 3), 77, np.uint8)  # a flat frame stays flat through JPEG and every resize
    for name in ("openvla_robot", "emma_x_robot", "openvla_libero"):
        assert np.abs(eval_image(flat, name).astype(int) - 77).max() <= 1
    # the LIBERO crop keeps the centre (side sqrt(0.9): 5.7 px off each edge of 224): a 3 px black border
    # is cut away, where the Bridge path keeps it
    framed = np.zeros((224, 224, 3), np.uint8)
    framed[3:-3, 3:-3] = 200
    assert eval_image(framed, "openvla_libero")[[0, -1]].mean() > 150
    assert eval_image(framed, "openvla_robot")[[0, -1]].mean() < 50
