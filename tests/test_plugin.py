"""The package is a LeRobot plugin: discovered by its distribution name, `emma` registered and documented."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys

import pytest
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from lerobot_emma import EmmaConfig


def test_distribution_name_is_importable_as_lerobot_expects():
    names = {dist.metadata["Name"] for dist in importlib.metadata.distributions()}
    assert "lerobot_policy_emma" in names
    __import__("lerobot_policy_emma")


def test_emma_config_is_registered_and_round_trips(tmp_path):
    assert PreTrainedConfig.get_choice_class("emma") is EmmaConfig
    config = EmmaConfig(device="cpu", backbone="tiny", cot_format="ecot", push_to_hub=False)
    config.save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert isinstance(loaded, EmmaConfig)
    assert (loaded.backbone, loaded.cot_format, loaded.type) == ("tiny", "ecot", "emma")


def test_policy_class_and_processors_resolve_by_naming_convention():
    from lerobot_emma.policy.modeling_emma import EmmaPolicy

    assert get_policy_class("emma") is EmmaPolicy
    pre, post = make_pre_post_processors(EmmaConfig(device="cpu", backbone="tiny", push_to_hub=False))
    names = {step["registry_name"] for p in (pre, post) for step in p.get_config()["steps"]}
    assert {"emma_pack_inputs", "normalizer_processor", "unnormalizer_processor"} <= names


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"cot_format": "xml"}, "cot_format"),
        ({"dtype": "fp8"}, "dtype"),
        ({"n_action_bins": 1}, "n_action_bins"),
        ({"gripper_source": "detector"}, "gripper_source"),
        ({"max_new_tokens": 0}, "max_new_tokens"),
    ],
)
def test_config_refuses_bad_values(kwargs, problem):
    with pytest.raises(ValueError, match=problem):
        EmmaConfig(device="cpu", **kwargs)


def test_validate_features_names_the_missing_camera_and_a_wrong_action():
    config = EmmaConfig(device="cpu")
    config.input_features = {"observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 64, 64))}
    with pytest.raises(ValueError, match=r"observation\.images\.image_0.*observation\.images\.wrist"):
        config.validate_features()
    config.input_features = {"observation.images.image_0": PolicyFeature(FeatureType.VISUAL, (3, 64, 64))}
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    with pytest.raises(ValueError, match="7-D"):
        config.validate_features()


def test_validate_features_drops_the_emma_columns_from_the_inputs():
    config = EmmaConfig(device="cpu")
    config.input_features = {
        "observation.images.image_0": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.emma.subtask": PolicyFeature(FeatureType.STATE, (1,)),
        "observation.emma.gripper_px": PolicyFeature(FeatureType.STATE, (2,)),
    }
    config.validate_features()
    assert list(config.input_features) == ["observation.images.image_0"]


def test_unknown_reasoning_refresh_is_refused():
    with pytest.raises(ValueError, match="every_step, every_n_steps, until_segment_end"):
        EmmaConfig(device="cpu", reasoning_refresh="every_segment")


def test_lerobot_train_lists_emma_options_without_discovery_flags(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=emma", "--help"],
        capture_output=True,
        text=True,
        cwd=tmp_path,  # not the checkout: the installed plugin must be found, not a folder on sys.path
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    for option in (
        "--policy.backbone",
        "--policy.camera_key",
        "--policy.cot_format",
        "--policy.max_new_tokens",
        "--policy.tokenizer_path",
        "--policy.gripper_source",
        "--policy.without_motion_plan",
        "--policy.reasoning_refresh",
    ):
        assert option in result.stdout
