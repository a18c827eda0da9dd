"""CoT targets and the generated-output parser, against the real Llama-2 tokenizer."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lerobot_emma.labels import describe_motions
from lerobot_emma.model import load_llama2_tokenizer
from lerobot_emma.reasoning import (
    COT_FORMATS,
    Ablations,
    ActionTokenizer,
    CotFields,
    ParsedReasoning,
    action_prefix_ids,
    build_target,
    ecot_prompt,
    emma_x_prompt,
    emma_x_prompt_ids,
    encode_prompt,
    openvla_prompt,
    openvla_prompt_ids,
    parse_generated,
    parse_text,
    target_text,
)
from lerobot_emma.reasoning.cot import EMMA_GRID, bins_to_ids, ids_to_bins

MOVEMENT = (
    "move forward 22 steps; move left 3 steps; move downward 25 steps; roll upward 178 steps; "
    "pitch downward 4 steps; yaw counterclockwise 90 steps; open gripper;"
)
FIELDS = CotFields(
    subtask="Lifting the pot",
    reason="The robot has grasped the pot and is raising it.",
    gripper_next=(105, 74),
    movement=MOVEMENT,
    actions=[[0, 1, 2, 3, 4, 5, 255], [128, 127, 200, 7, 64, 32, 16]],
    task="lift the pot",
    plan="grasp the pot, lift it",
    visible_objects="the pot [10, 20, 30, 40], the towel [1, 2, 3, 4]",
    move_reason="The pot must go up.",
    move="move up",
    gripper_positions=[(112, 87), (115, 90)],
)
ONE_STEP = CotFields(**{**FIELDS.__dict__, "actions": FIELDS.actions[:1]})
ALL_ABLATIONS = [Ablations(*flags) for flags in itertools.product([False, True], repeat=3)]
AT = ActionTokenizer()


@pytest.fixture(scope="module")
def tok(llama2_tokenizer_model):
    return load_llama2_tokenizer(llama2_tokenizer_model)


def _chars(tok, bins: list[int]) -> str:
    return "".join(tok.convert_ids_to_tokens(bins_to_ids(bins, AT)))


def _fields_for(cot_format: str, fields: CotFields = FIELDS) -> CotFields:
    return (
        fields if cot_format == "emma_x" else CotFields(**{**fields.__dict__, "actions": fields.actions[:1]})
    )


def _prompt(tok, cot_format: str) -> tuple[str, list[int]]:
    if cot_format == "emma_x":
        return emma_x_prompt("lift the pot", [105, 70]), emma_x_prompt_ids(tok, "lift the pot", [105, 70])
    if cot_format == "ecot":
        return ecot_prompt("lift the pot"), encode_prompt(tok, ecot_prompt("lift the pot"), False)
    return openvla_prompt("lift the pot"), openvla_prompt_ids(tok, "lift the pot")


def test_emma_x_text_is_the_release_string(tok):
    groups = ";".join(_chars(tok, group) for group in FIELDS.actions)
    expected = (
        "REASONING: The robot has grasped the pot and is raising it.\nSUBTASK: Lifting the pot\n"
        "\nNEXT GRIPPER: [105, 74]\n"
        f"\nMOVEMENT:\n{MOVEMENT}\n"
        f"\nPOLICIES:\n{groups}"  # the release's final "\n" is stripped by PurePromptBuilder
    )
    assert target_text(tok, FIELDS, "emma_x") == expected


@pytest.mark.parametrize(
    ("ablations", "layout"),
    [
        (Ablations(without_motion_plan=True), "R\nP\nX"),  # no_movement
        (Ablations(without_lookahead_gripper=True), "R\nM\nX"),  # no_position
        (Ablations(without_grounded_reasoning=True), "P\nM\nX"),  # no_reason
        (
            Ablations(without_grounded_reasoning=True, without_lookahead_gripper=True),
            "M\nX",
        ),  # movement_policy
        (Ablations(True, True, True), "X"),  # action_policy_only
    ],
)
def test_emma_x_ablations_match_the_release_mixes(tok, ablations, layout):
    blocks = {
        "R": f"REASONING: {FIELDS.reason}\nSUBTASK: {FIELDS.subtask}\n",
        "P": "NEXT GRIPPER: [105, 74]\n",
        "M": f"MOVEMENT:\n{MOVEMENT}\n",
        "X": "POLICIES:\n" + ";".join(_chars(tok, group) for group in FIELDS.actions),
    }
    expected = "".join(blocks.get(c, c) for c in layout)
    assert target_text(tok, FIELDS, "emma_x", ablations) == expected


def test_ecot_layout(tok):
    text = "TASK: " + target_text(tok, ONE_STEP, "ecot")
    assert text == (
        "TASK: lift the pot PLAN: grasp the pot, lift it VISIBLE OBJECTS: the pot [10, 20, 30, 40], the "
        "towel [1, 2, 3, 4] SUBTASK REASONING: The robot has grasped the pot and is raising it. SUBTASK: "
        "Lifting the pot MOVE REASONING: The pot must go up. MOVE: move up GRIPPER POSITION: "
        f"[112, 87, 115, 90] ACTION: {_chars(tok, ONE_STEP.actions[0])}"
    )
    dropped = "TASK: " + target_text(tok, ONE_STEP, "ecot", Ablations(True, True, True))
    assert (
        dropped
        == f"TASK: lift the pot PLAN: grasp the pot, lift it VISIBLE OBJECTS: {ONE_STEP.visible_objects} "
        + (f"ACTION: {_chars(tok, ONE_STEP.actions[0])}")
    )


def test_an_unknown_gripper_track_is_ecots_empty_value(tok):
    """ECoT writes `""` for no track, so its tag is followed by two spaces (`ecot.md` §1.4, §3.3)."""
    fields = CotFields(**{**ONE_STEP.__dict__, "gripper_positions": []})
    text = target_text(tok, fields, "ecot")
    assert text.endswith(f"MOVE: move up GRIPPER POSITION:  ACTION: {_chars(tok, ONE_STEP.actions[0])}")
    parsed = parse_generated(build_target(tok, fields, "ecot").ids, tok, AT, "ecot")
    assert parsed.complete and parsed.gripper_positions == []


@pytest.mark.parametrize("value", ["email a@b.c", "email a@b.c @ noon"])
def test_an_at_sign_in_a_value_is_kept_where_ecots_loader_splits_on_it(tok, value):
    """ECoT joins tags as `TASK@value@PLAN@...` and splits on `@` (`ecot.md` §1.3): one `@` in a value
    raises in its loader, two shift the pairs (`email a@b.c @ noon` becomes `TASK: email a b.c   noon`).
    We never join on `@`: the value reaches the target and comes back from the parser intact."""
    fields = CotFields(**{**ONE_STEP.__dict__, "task": value, "move_reason": value})
    text = target_text(tok, fields, "ecot")
    assert text.startswith(f"{value} PLAN: ") and f"MOVE REASONING: {value} MOVE: " in text
    parsed = parse_generated(build_target(tok, fields, "ecot").ids, tok, AT, "ecot")
    assert parsed.complete and parsed.task == value and parsed.move_reason == value


def test_an_off_image_gripper_track_is_written_and_parsed_as_ecots_fit_writes_it(tok):
    fields = CotFields(**{**ONE_STEP.__dict__, "gripper_positions": [(-3, 40), (256, 300)]})
    assert "GRIPPER POSITION: [-3, 40, 256, 300] ACTION: " in target_text(tok, fields, "ecot")
    parsed = parse_generated(build_target(tok, fields, "ecot").ids, tok, AT, "ecot")
    assert parsed.complete and parsed.gripper_positions == [(-3, 40), (256, 300)]


def test_openvla_target_is_seven_ids_and_eos(tok):
    target = build_target(tok, ONE_STEP, "openvla")
    assert target.ids == [*bins_to_ids(ONE_STEP.actions[0], AT), 2]
    assert target.action_positions == list(range(7))


@pytest.mark.parametrize("cot_format", COT_FORMATS)
@pytest.mark.parametrize("ablations", ALL_ABLATIONS)
def test_ids_equal_the_release_whole_string_tokenisation(tok, cot_format, ablations):
    if cot_format == "emma_x":  # every action id once, so no action character merges with a neighbour
        bins = list(range(256)) + [0] * 3
        fields = CotFields(**{**FIELDS.__dict__, "actions": [bins[i : i + 7] for i in range(0, 259, 7)]})
    else:
        fields = ONE_STEP
    prompt, prompt_ids = _prompt(tok, cot_format)
    target = build_target(tok, fields, cot_format, ablations)
    whole = tok(f"{prompt} {target_text(tok, fields, cot_format, ablations)}</s>")["input_ids"]
    assert prompt_ids + target.ids == whole
    assert [target.ids[i] for i in target.action_positions] == [
        i for group in fields.actions for i in bins_to_ids(group, AT)
    ]


def test_empty_first_value_keeps_the_whole_string_context(tok):
    fields = CotFields(**{**ONE_STEP.__dict__, "task": ""})
    prompt, prompt_ids = _prompt(tok, "ecot")
    whole = tok(f"{prompt} {target_text(tok, fields, 'ecot')}</s>")["input_ids"]
    assert prompt_ids + build_target(tok, fields, "ecot").ids == whole


def _expected(fields: CotFields, cot_format: str, ablations: Ablations) -> dict:
    """What the parser must give back for a target built from `fields`."""
    out: dict = {"actions": fields.actions, "complete": True, "problems": []}
    if cot_format == "emma_x":
        if not ablations.without_grounded_reasoning:
            out |= {"subtask": fields.subtask, "reason": fields.reason}
        if not ablations.without_lookahead_gripper:
            out["gripper_next"] = fields.gripper_next
        if not ablations.without_motion_plan:
            out["movement"] = fields.movement
    elif cot_format == "ecot":
        out |= {"task": fields.task, "plan": fields.plan, "visible_objects": fields.visible_objects}
        if not ablations.without_grounded_reasoning:
            out |= {"subtask": fields.subtask, "reason": fields.reason}
        if not ablations.without_motion_plan:
            out |= {"move": fields.move, "move_reason": fields.move_reason}
        if not ablations.without_lookahead_gripper:
            out["gripper_positions"] = fields.gripper_positions
    return out


def _check_round_trip(tok, fields: CotFields, cot_format: str, ablations: Ablations) -> ParsedReasoning:
    parsed = parse_generated(
        build_target(tok, fields, cot_format, ablations).ids, tok, AT, cot_format, ablations
    )
    expected = _expected(fields, cot_format, ablations)
    assert {key: getattr(parsed, key) for key in expected} == expected
    return parsed


@pytest.mark.parametrize("cot_format", COT_FORMATS)
@pytest.mark.parametrize("ablations", ALL_ABLATIONS)
def test_round_trip(tok, cot_format, ablations):
    parsed = _check_round_trip(tok, _fields_for(cot_format), cot_format, ablations)
    if cot_format == "emma_x" and not ablations.without_motion_plan:
        assert parsed.movement_plan is not None and parsed.movement_plan.gripper_open


def test_parser_accepts_the_trailing_newline_and_flags_cut_output(tok):
    target = build_target(tok, FIELDS, "emma_x").ids
    with_newline = parse_generated([*target[:-1], 13, 2], tok, AT, "emma_x")
    assert with_newline.complete and with_newline.actions == FIELDS.actions
    for cut in range(len(target)):
        parsed = parse_generated(target[:cut], tok, AT, "emma_x")
        assert not parsed.complete and parsed.problems
        assert all(len(group) == 7 for group in parsed.actions)


def test_malformed_groups_are_dropped(tok):
    head = build_target(tok, CotFields(actions=[[1] * 7]), "emma_x", Ablations(True, True, True)).ids[:-8]
    six, seven = bins_to_ids([3] * 6, AT), bins_to_ids([4] * 7, AT)
    parsed = parse_generated([*head, *six, 29936, *seven, 29936, *seven, 29871, 2], tok, AT, "emma_x")
    assert parsed.actions == [[4] * 7, [4] * 7] and not parsed.complete
    eos_in_window = parse_generated([29871, *seven[:6], 2], tok, AT, "openvla")  # ECoT bug: EOS as 7th id
    assert eos_in_window.actions == [] and not eos_in_window.complete


def test_normalised_movement_layout_still_gives_the_policies(tok):
    text = (
        f"REASONING: r\nSUBTASK: s\n\nNEXT GRIPPER: [1, 2]\n\nMOVEMENT:\n{_chars(tok, [5] * 7)}\nPOLICIES:\n"
    )
    ids = tok(text, add_special_tokens=False)["input_ids"] + bins_to_ids([9] * 7, AT) + [2]
    parsed = parse_generated(ids, tok, AT, "emma_x")
    assert parsed.actions == [[9] * 7] and parsed.movement_plan is None and parsed.gripper_next == (1, 2)


def test_action_prefix_ids(tok):
    assert action_prefix_ids(tok, "emma_x") == [349, 5607, 2965, 29059, 29901, 13]  # "▁P OL IC IES : \n"
    assert action_prefix_ids(tok, "emma_x", after_prompt=False)[:2] == [13, 29925]  # "\n", "P"
    assert tok.decode(action_prefix_ids(tok, "ecot")) == "ACTION: "
    assert action_prefix_ids(tok, "openvla") == []


def test_bins_follow_the_action_tokenizer():
    values = np.array([-1.0, 1.0, 0.0])
    ids = AT.encode(values).tolist()
    assert ids_to_bins(ids, AT) == [0, 255, 127] and bins_to_ids([0, 255, 127], AT) == ids


def test_off_grid_look_ahead_is_written_and_parsed_as_the_release_writes_it(tok):
    fields = CotFields(**{**ONE_STEP.__dict__, "gripper_next": (-2, 229)})
    assert "NEXT GRIPPER: [-2, 229]\n" in target_text(tok, fields, "emma_x")
    parsed = parse_generated(build_target(tok, fields, "emma_x").ids, tok, AT, "emma_x")
    assert parsed.gripper_next == (-2, 229) and parsed.complete
    for text in ("[-2, 2290000]", "[--2, 3]", "[1.5, 2]", "[1, 2, 3]", "[99999999, 1]"):
        parsed = parse_text(f"NEXT GRIPPER: {text}\nPOLICIES:\n", "emma_x")
        assert parsed.gripper_next is None and any("NEXT GRIPPER" in p for p in parsed.problems)


def test_build_rejects_bad_fields(tok):
    with pytest.raises(ValueError):
        build_target(tok, CotFields(actions=[[1] * 6]), "emma_x")
    with pytest.raises(ValueError):
        build_target(tok, CotFields(actions=[[256] * 7], gripper_next=(1, 2)), "emma_x")
    with pytest.raises(ValueError):
        build_target(tok, FIELDS, "openvla")  # two groups
    with pytest.raises(ValueError):
        build_target(tok, CotFields(actions=[[1] * 7]), "emma_x")  # NEXT GRIPPER on, no gripper
    with pytest.raises(ValueError):
        build_target(tok, ONE_STEP, "nope")


def _check_types(parsed: ParsedReasoning) -> None:
    assert isinstance(parsed, ParsedReasoning)
    assert isinstance(parsed.complete, bool) and all(isinstance(p, str) for p in parsed.problems)
    assert all(len(group) == 7 and all(0 <= b < 256 for b in group) for group in parsed.actions)
    for name in ("subtask", "reason", "movement", "task", "plan", "visible_objects", "move_reason", "move"):
        assert getattr(parsed, name) is None or isinstance(getattr(parsed, name), str)
    assert parsed.gripper_next is None or all(isinstance(v, int) for v in parsed.gripper_next)


_INTERESTING_IDS = [
    2,
    13,
    29871,
    29901,
    29936,
    2056,
    349,
    5607,
    2965,
    29059,
    319,
    9838,
    31743,
    31744,
    31999,
    32000,
]


@settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    text=st.text(max_size=120),
    ids=st.lists(
        st.one_of(st.integers(0, 32063), st.sampled_from(_INTERESTING_IDS), st.integers(31744, 31999)),
        max_size=40,
    ),
    cot_format=st.sampled_from(COT_FORMATS),
)
def test_parser_never_raises(tok, text, ids, cot_format):
    _check_types(parse_text(text, cot_format))
    _check_types(parse_generated(ids, tok, AT, cot_format))


_WORDS = st.text(alphabet="abcXYZ019 ,.'-()[]é中🙂", max_size=30).map(str.strip)
_GRID = st.integers(-40, EMMA_GRID + 40)  # the release writes off-frame look-ahead points unclamped


@st.composite
def _fields(draw) -> CotFields:
    motion = np.array(
        [[*draw(st.lists(st.integers(-400, 400), min_size=6, max_size=6)), draw(st.booleans())]]
    )
    bins = st.lists(st.integers(0, 255), min_size=7, max_size=7)
    return CotFields(
        subtask=draw(_WORDS),
        reason=draw(_WORDS),
        gripper_next=(draw(_GRID), draw(_GRID)),
        movement=describe_motions(motion.astype(np.float64))[0],
        actions=draw(st.lists(bins, min_size=1, max_size=4)),
        task=draw(_WORDS),
        plan=draw(_WORDS),
        visible_objects=draw(_WORDS),
        move_reason=draw(_WORDS),
        move=draw(_WORDS),
        gripper_positions=draw(st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255)), max_size=5)),
    )


@settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fields=_fields(), cot_format=st.sampled_from(COT_FORMATS), flags=st.tuples(*[st.booleans()] * 3))
def test_well_formed_output_round_trips(tok, fields, cot_format, flags):
    _check_round_trip(tok, _fields_for(cot_format, fields), cot_format, Ablations(*flags))
