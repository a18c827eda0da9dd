"""`make_emma_pre_post_processors` on a batch of the built sample dataset: shapes, prompt masking, clamp,
the raw gripper around the (un)normaliser."""

from __future__ import annotations

import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyProcessorPipeline,
    TransitionKey,
    create_transition,
)
from policy_fixtures import raw_batch, tiny_config

from lerobot_emma import schema
from lerobot_emma.model import tiny_config as backbone_tiny_config
from lerobot_emma.model.modeling import IGNORE_INDEX
from lerobot_emma.policy.action_steps import RAW_GRIPPER, EmmaClampActionStep, EmmaStashGripperStep
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.processor_emma import (
    ACTION_MASK,
    ATTENTION_MASK,
    INPUT_IDS,
    LABELS,
    PIXEL_VALUES,
    PROMPT_LENGTH,
    UNKNOWN_ON_GRID,
    EmmaPackInputsStep,
    backbone_config,
    make_emma_pre_post_processors,
    pixel_on_grid,
)
from lerobot_emma.reasoning.parse import parse_generated
from lerobot_emma.reasoning.prompts import VICUNA_SYSTEM_PROMPT, emma_x_prompt_ids

STANDARD_STEPS = {
    "rename_observations_processor",
    "normalizer_processor",
    "unnormalizer_processor",
    "device_processor",
}


def _registry_names(pipeline: PolicyProcessorPipeline) -> list[str]:
    return [entry.get("registry_name") for entry in pipeline.get_config()["steps"]]


def action_quantiles(dataset) -> tuple[torch.Tensor, torch.Tensor]:
    stats = dataset.meta.stats["action"]
    return torch.as_tensor(stats["q01"]).float(), torch.as_tensor(stats["q99"]).float()


def test_pipelines_hold_the_standard_and_emma_steps(make_tiny):
    _, pre, post = make_tiny()
    assert STANDARD_STEPS.issubset({*_registry_names(pre), *_registry_names(post)})
    normalise = ["emma_stash_gripper", "normalizer_processor", "emma_clamp_action"]
    unnormalise = ["emma_stash_gripper", "unnormalizer_processor", "emma_gripper_passthrough"]
    assert _registry_names(pre)[2:5] == normalise and _registry_names(post)[:3] == unnormalise


def test_emma_columns_are_not_normalised_inputs(make_tiny):
    policy, _, _ = make_tiny()
    assert not [
        k for k in policy.config.input_features if k.startswith(("observation.emma.", "observation.ecot."))
    ]
    assert policy.config.camera_key in policy.config.input_features


def test_training_batch_is_prompt_plus_target_with_prompt_masked(make_tiny, emma_dataset):
    policy, pre, _ = make_tiny()
    batch = pre(raw_batch(emma_dataset, [0, 3, 7, 12]))
    ids, mask, labels = batch[INPUT_IDS], batch[ATTENTION_MASK], batch[LABELS]
    assert batch[PIXEL_VALUES].shape == (4, 6, 224, 224)
    assert ids.shape == mask.shape == labels.shape == batch[ACTION_MASK].shape
    for b in range(4):
        n, length = int(batch[PROMPT_LENGTH][b]), int(mask[b].sum())
        assert ids[b, 0] == 1 and (labels[b, :n] == IGNORE_INDEX).all()  # BOS, prompt not trained
        assert (labels[b, n:length] == ids[b, n:length]).all() and ids[b, length - 1] == 2  # target + EOS
        assert (labels[b, length:] == IGNORE_INDEX).all() and (mask[b, length:] == 0).all()  # right pad
        assert int(batch[ACTION_MASK][b].sum()) == 7
        assert "CURRENT GRIPPER: [0, 0]" in policy.tokenizer.decode(ids[b, :n])  # NaN pixel: the release's
        parsed = parse_generated(
            ids[b, n:length].tolist(), policy.tokenizer, policy.action_tokenizer, "emma_x"
        )
        assert parsed.subtask == batch[schema.SUBTASK][b] and parsed.actions  # NEXT GRIPPER dropped: NaN
        assert parsed.movement == batch[schema.MOTION_PLAN][b]


def test_action_is_clamped_with_the_raw_gripper(make_tiny, emma_dataset):
    _, pre, _ = make_tiny()
    raw = raw_batch(emma_dataset, list(range(0, 40, 4)))
    batch = pre(dict(raw))
    action = batch["action"]
    assert action.abs().max() <= 1.0 and RAW_GRIPPER not in batch
    torch.testing.assert_close(action[:, 6], raw["action"][:, 6].clamp(-1, 1))


def lerobot_train_overrides(config, stats) -> dict:
    """The processor overrides `lerobot-train --policy.path` passes (lerobot/scripts/lerobot_train.py)."""
    return {
        "preprocessor_overrides": {
            "device_processor": {"device": "cpu"},
            "normalizer_processor": {
                "features": {**config.input_features, **config.output_features},
                "norm_map": config.normalization_mapping,
                "stats": stats,
            },
            "rename_observations_processor": {"rename_map": {}},
        },
        "postprocessor_overrides": {
            "unnormalizer_processor": {
                "features": config.output_features,
                "norm_map": config.normalization_mapping,
                "stats": stats,
            },
        },
    }


def test_stats_free_processors_keep_the_raw_gripper_under_lerobot_train_stats(
    make_tiny, emma_dataset, llama2_tokenizer_model, tmp_path
):
    """A base exported without --dataset.*: `lerobot-train` gives only the (un)normaliser statistics."""
    for part in make_emma_pre_post_processors(tiny_config(llama2_tokenizer_model)):
        part.save_pretrained(tmp_path)
    config = make_tiny()[0].config  # the features `make_policy` takes from the dataset
    stats = emma_dataset.meta.stats
    pre, post = make_pre_post_processors(
        config, pretrained_path=str(tmp_path), dataset_stats=stats, **lerobot_train_overrides(config, stats)
    )
    q01, q99 = action_quantiles(emma_dataset)
    raw = raw_batch(emma_dataset, [0, 3])
    raw["action"][:, 6] = torch.tensor([1.0, 0.0])
    action = pre(dict(raw))["action"]
    torch.testing.assert_close(action[:, 6], torch.tensor([1.0, 0.0]))
    expected = (2 * (raw["action"] - q01) / (q99 - q01) - 1).clamp(-1, 1)
    torch.testing.assert_close(action[:, :6], expected[:, :6])

    predicted = torch.tensor([[0.5, -0.5, 0.0, 1.0, -1.0, 0.25, 1.0], [0.1, 0.2, -0.3, 0.4, 0.0, -1.0, 0.0]])
    actions = post(predicted)
    torch.testing.assert_close(actions[:, 6], predicted[:, 6])
    torch.testing.assert_close(actions[:, :6], ((predicted + 1) * (q99 - q01) / 2 + q01)[:, :6])


def test_action_chunks_keep_the_raw_gripper_both_ways(make_tiny, emma_dataset):
    """(B, K, 7) actions: the gripper is the last dim's entry 6 in every step of the chunk."""
    _, pre, post = make_tiny()
    q01, q99 = action_quantiles(emma_dataset)
    chunk = torch.rand(2, 4, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1
    chunk[..., 6] = torch.tensor([0.0, 1.0]).repeat(2, 2)
    transition = create_transition(action=chunk)
    kinds = EmmaStashGripperStep | NormalizerProcessorStep | EmmaClampActionStep
    for step in [s for s in pre.steps if isinstance(s, kinds)]:
        transition = step(transition)
    normalised = transition[TransitionKey.ACTION]
    assert RAW_GRIPPER not in transition[TransitionKey.COMPLEMENTARY_DATA]
    torch.testing.assert_close(normalised[..., 6], chunk[..., 6])
    expected = (2 * (chunk - q01) / (q99 - q01) - 1).clamp(-1, 1)
    torch.testing.assert_close(normalised[..., :6], expected[..., :6])
    actions = post(chunk)
    torch.testing.assert_close(actions[..., 6], chunk[..., 6])
    torch.testing.assert_close(actions[..., :6], ((chunk + 1) * (q99 - q01) / 2 + q01)[..., :6])


def test_restoring_without_a_stash_is_refused():
    with pytest.raises(KeyError, match="needs emma_stash_gripper"):
        EmmaClampActionStep()(create_transition(action=torch.zeros(1, 7)))


def test_gripper_pixel_reaches_the_prompt_on_the_224_grid(make_tiny, emma_dataset):
    policy, pre, _ = make_tiny()
    raw = raw_batch(emma_dataset, [0, 1])
    raw[schema.GRIPPER_PX] = torch.tensor([[0.5, 0.25], [float("nan"), 0.1]])
    raw[schema.LOOKAHEAD_GRIPPER_PX] = torch.tensor([[0.75, 0.5], [0.2, 0.2]])
    batch = pre(raw)
    n0, n1 = batch[PROMPT_LENGTH].tolist()
    assert "CURRENT GRIPPER: [112, 56]" in policy.tokenizer.decode(batch[INPUT_IDS][0, :n0])
    assert "CURRENT GRIPPER: [0, 0]" in policy.tokenizer.decode(batch[INPUT_IDS][1, :n1])
    assert "NEXT GRIPPER: [168, 112]" in policy.tokenizer.decode(batch[INPUT_IDS][0, n0:])


def test_an_unknown_gripper_is_prompted_as_the_release_does(make_tiny):
    """The release's detector gives (-1, -1) and converts it with int(x * 224 / 256): `[0, 0]`, whose
    first differing token is `▁[` (518), where `[-1, -1]` would start with `▁[-` (21069)."""
    policy, pre, _ = make_tiny()
    pack = next(step for step in pre.steps if isinstance(step, EmmaPackInputsStep))
    assert UNKNOWN_ON_GRID == (int(-1 * 224 / 256), int(-1 * 224 / 256)) == (0, 0)
    ids = pack.prompt_ids("put carrot on plate", None)
    assert ids == emma_x_prompt_ids(policy.tokenizer, "put carrot on plate", [0, 0])
    assert 21069 not in ids and ids.count(518) == 1


def test_pixels_convert_to_the_grid_as_the_release_does_off_the_frame_too():
    """int(x * 224 / 256) of the release's 256-frame pixels, negative and past 255 included."""
    for x in range(-20, 280):
        for y in (-9, -3, 0, 128, 255, 256, 275):
            assert pixel_on_grid(torch.tensor([x / 256, y / 256])) == (int(x * 224 / 256), int(y * 224 / 256))
    assert pixel_on_grid(torch.tensor([-10 / 256, -3 / 256])) == (-8, -2)  # truncated toward zero
    assert pixel_on_grid(torch.tensor([float("nan"), 0.5])) is None and pixel_on_grid(None) is None


def test_off_grid_pixels_reach_prompt_and_target_unclamped(make_tiny, emma_dataset):
    policy, pre, _ = make_tiny()
    raw = raw_batch(emma_dataset, [0])
    raw[schema.GRIPPER_PX] = torch.tensor([[-10 / 256, -3 / 256]])
    raw[schema.LOOKAHEAD_GRIPPER_PX] = torch.tensor([[-3 / 256, 262 / 256]])  # the release's [-2, 229]
    batch = pre(raw)
    n = int(batch[PROMPT_LENGTH][0])
    assert "CURRENT GRIPPER: [-8, -2]" in policy.tokenizer.decode(batch[INPUT_IDS][0, :n])
    target = batch[INPUT_IDS][0, n : int(batch[ATTENTION_MASK][0].sum())].tolist()
    assert "NEXT GRIPPER: [-2, 229]" in policy.tokenizer.decode(target)
    parsed = parse_generated(target, policy.tokenizer, policy.action_tokenizer, "emma_x")
    assert parsed.gripper_next == (-2, 229) and parsed.complete


def test_an_ecot_training_row_is_ecots_whole_string_tokenised(make_tiny, emma_dataset):
    """ECoT's `{prompt} {TAG value ...} ACTION: {7 action chars}</s>` from the row's columns
    (`../shared/reference/ecot.md` §1.2-1.4): an empty value leaves its tag followed by two spaces."""
    policy, pre, _ = make_tiny(cot_format="ecot")
    raw = raw_batch(emma_dataset, [0, 7])
    column = {name: raw[getattr(schema, name)] for name in ("ECOT_PLAN", "ECOT_MOVE", "REASON", "SUBTASK")}
    tracks = raw[schema.ECOT_GRIPPER_POSITION] = ["[1, 2, 3, 4, 5, 6, 7, 8, 9, 10]", ""]  # one unknown
    objects = raw[schema.ECOT_VISIBLE_OBJECTS] = ["the pot [10, 20, 30, 40], the towel [1, 2, 3, 4]", ""]
    batch = pre(raw)
    tok = policy.tokenizer
    for b in range(2):
        ids = batch[INPUT_IDS][b, : int(batch[ATTENTION_MASK][b].sum())].tolist()
        actions = "".join(tok.convert_ids_to_tokens(ids[-8:-1]))
        task = raw["task"][b]
        text = (
            f"{VICUNA_SYSTEM_PROMPT} USER: What action should the robot take to {task.lower()}? ASSISTANT: "
            f"TASK: {task} PLAN: {column['ECOT_PLAN'][b]} VISIBLE OBJECTS: {objects[b]} "
            f"SUBTASK REASONING: {column['REASON'][b]} SUBTASK: {column['SUBTASK'][b]} MOVE REASONING:  "
            f"MOVE: {column['ECOT_MOVE'][b]} GRIPPER POSITION: {tracks[b]} "
            f"ACTION: {actions}</s>"
        )
        assert ids == tok(text)["input_ids"]
        assert (
            int(batch[ACTION_MASK][b].sum()) == 7 and batch[ACTION_MASK][b, len(ids) - 8 : len(ids) - 1].all()
        )
        n = int(batch[PROMPT_LENGTH][b])
        parsed = parse_generated(ids[n:], tok, policy.action_tokenizer, "ecot")
        assert (
            parsed.complete
            and parsed.plan == raw[schema.ECOT_PLAN][b]
            and parsed.move == raw[schema.ECOT_MOVE][b]
        )
    assert " GRIPPER POSITION:  ACTION: " in tok.decode(batch[INPUT_IDS][1])


# `▁T AS K :`, the end of ECoT's prompt (`../shared/reference/ecot.md` §1.4); `Out :`, the end of Emma-X's
ECOT_PROMPT_END, EMMA_PROMPT_END, SPACE_ID, EOS_ID = [323, 3289, 29968, 29901], [3744, 29901], 29871, 2


def _rows(batch):
    """Per row: ids, labels (up to the padding) and the prompt length."""
    for b in range(len(batch[PROMPT_LENGTH])):
        length = int(batch[ATTENTION_MASK][b].sum())
        yield batch[INPUT_IDS][b, :length], batch[LABELS][b], int(batch[PROMPT_LENGTH][b]), length


def test_ecots_labels_are_its_input_ids_prompt_included(make_tiny, emma_dataset):
    """ECoT trains on the whole sequence, the 50-odd ids of its Vicuna prompt included (ecot.md §1.4:
    `Labels = input_ids, unmasked`); `label_mask=answer` masks the prompt as the other formats do."""
    _, pre, _ = make_tiny(cot_format="ecot")
    _, answer_pre, _ = make_tiny(cot_format="ecot", label_mask="answer")
    raw = raw_batch(emma_dataset, [0, 7])
    for ids, labels, n, length in _rows(pre(raw)):
        assert n > 50 and ids[n - 4 : n].tolist() == ECOT_PROMPT_END
        assert labels[:length].tolist() == ids.tolist()  # BOS's label is never predicted (no logit before it)
        assert (labels[length:] == IGNORE_INDEX).all()
    for ids, labels, n, length in _rows(answer_pre(raw)):
        assert (labels[:n] == IGNORE_INDEX).all() and labels[n:length].tolist() == ids[n:].tolist()


def test_emma_x_masks_its_prompt_up_to_out_and_openvla_trains_its_actions_and_eos(make_tiny, emma_dataset):
    """Emma-X's `mask_inst`: everything up to `Out:` masked, the answer from its first piece (`▁RE`) on
    trained (emma_x.md §7). OpenVLA: only the 7 action ids and EOS, the lone space 29871 before them
    masked (openvla.md). `label_mask` changes neither."""
    raw = raw_batch(emma_dataset, [0, 7])
    for label_mask in ("release", "answer"):
        _, emma_pre, _ = make_tiny(label_mask=label_mask)
        for ids, labels, n, length in _rows(emma_pre(raw)):
            assert ids[n - 2 : n].tolist() == EMMA_PROMPT_END and (labels[:n] == IGNORE_INDEX).all()
            assert labels[n:length].tolist() == ids[n:].tolist()
        _, openvla_pre, _ = make_tiny(cot_format="openvla", label_mask=label_mask)
        for ids, labels, n, length in _rows(openvla_pre(raw)):
            trained = (labels != IGNORE_INDEX).nonzero().flatten().tolist()
            assert trained == list(range(length - 8, length)) and length - 8 == n and ids[n - 1] == SPACE_ID
            assert ids[-1] == EOS_ID


def test_ecots_prompt_tokens_are_logged_apart_from_its_reasoning(make_tiny, emma_dataset):
    raw = raw_batch(emma_dataset, [0, 7])
    policy, pre, _ = make_tiny(cot_format="ecot")
    _, stats = policy.forward(pre(raw))
    answer_policy, answer_pre, _ = make_tiny(cot_format="ecot", label_mask="answer")
    _, answer_stats = answer_policy.forward(answer_pre(raw))
    assert "prompt_loss" in stats and "prompt_loss" not in answer_stats
    assert stats["cot_loss"] == pytest.approx(answer_stats["cot_loss"], rel=1e-5)  # same model and answer
    assert stats["n_target_tokens"] > answer_stats["n_target_tokens"] + 2 * 55


def test_ecot_training_on_a_dataset_without_ecot_columns_says_what_to_rebuild(make_tiny, emma_dataset):
    _, pre, _ = make_tiny(cot_format="ecot")
    raw = raw_batch(emma_dataset, [0])
    del raw[schema.ECOT_MOVE]
    with pytest.raises(KeyError, match=r"observation\.ecot\.move.*rebuild the dataset"):
        pre(raw)


def test_pack_step_serialises_plain_values_only(make_tiny):
    _, pre, _ = make_tiny()
    step = next(s for s in pre.steps if isinstance(s, EmmaPackInputsStep))
    config = step.get_config()
    assert all(isinstance(v, str | bool | int) for v in config.values())
    assert config["tokenizer_path"].endswith("tokenizer.model")


def test_a_hub_backbone_fetches_only_its_config_and_tokenizer(hub_file_downloads, tmp_path):
    """Offline (`hub_file_downloads`): no snapshot of the backbone's weights is downloaded."""
    backbone_tiny_config().to_json_file(tmp_path / "config.json")
    assert backbone_config(EmmaConfig(backbone="openvla/openvla-7b")) == backbone_tiny_config()
    tokenizer = EmmaConfig(backbone="openvla/openvla-7b").resolved_tokenizer_path()
    assert tokenizer == str(tmp_path / "tokenizer.model")
    repo = "openvla/openvla-7b"
    assert hub_file_downloads == [(repo, "config.json", None), (repo, "tokenizer.model", None)]
