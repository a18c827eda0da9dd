"""The protocol's messages read defensively (`serve.wire`), and the chunk timesteps, on hand-made values."""

from __future__ import annotations

import collections
import pickle
import re
from dataclasses import dataclass
from ipaddress import ip_address

import grpc
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.transport import services_pb2

from lerobot_emma.serve.server import stamp_chunk
from lerobot_emma.serve.wire import (
    PolicyNeeds,
    Refused,
    check_instructions,
    decode,
    peer_address,
    receive_chunks,
)
from lerobot_emma.utils.safe_pickle import allowing

State = services_pb2.TransferState
NEEDS = PolicyNeeds(camera_key="observation.images.image_0", state_dim=7, gripper_from_robot=True)
POSE = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]


def chunk(state: int, data: bytes) -> services_pb2.Observation:
    return services_pb2.Observation(transfer_state=state, data=data)


def features(state_names: list[str], camera: str = "front") -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": (len(state_names),), "names": state_names},
        f"observation.images.{camera}": {"dtype": "image", "shape": (48, 64, 3), "names": ["h", "w", "c"]},
    }


def test_chunks_are_joined_and_checked():
    parts = [
        chunk(State.TRANSFER_BEGIN, b"ab"),
        chunk(State.TRANSFER_MIDDLE, b"cd"),
        chunk(State.TRANSFER_END, b"e"),
    ]
    assert receive_chunks(iter(parts), limit_bytes=5) == b"abcde"
    assert receive_chunks(iter([chunk(State.TRANSFER_END, b"xyz")]), limit_bytes=5) == b"xyz"
    for messages, code, match in (
        (parts, grpc.StatusCode.RESOURCE_EXHAUSTED, "over the server's limit of 0.0 MiB"),
        (parts[:2], grpc.StatusCode.INVALID_ARGUMENT, "the stream ended after 4 bytes"),
        ([chunk(State.TRANSFER_UNKNOWN, b"a")], grpc.StatusCode.INVALID_ARGUMENT, "unknown transfer state 0"),
    ):
        with pytest.raises(Refused, match=match) as caught:
            receive_chunks(
                iter(messages), limit_bytes=4 if code is grpc.StatusCode.RESOURCE_EXHAUSTED else 99
            )
        assert caught.value.code == code


@pytest.mark.parametrize(
    ("peer", "address"),
    [
        ("ipv4:127.0.0.1:48350", ip_address("127.0.0.1")),
        ("ipv6:%5B::1%5D:48350", ip_address("::1")),  # as grpc 1.86 writes an IPv6 peer
        ("ipv6:[fe80::1]:9", ip_address("fe80::1")),
        ("unix:/tmp/emma.sock", None),
    ],
)
def test_the_peer_address_is_read_from_grpc_s_peer_string(peer: str, address):
    assert peer_address(peer) == address


def test_decode_takes_only_the_expected_protocol_class():
    config = RemotePolicyConfig("emma", "path", {}, 1)
    assert decode(pickle.dumps(config), RemotePolicyConfig, "peer") == config
    with pytest.raises(Refused, match="expected a TimedObservation, got RemotePolicyConfig") as caught:
        decode(pickle.dumps(config), TimedObservation, "peer")
    assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(Refused, match=r"peer: refused to load global collections\.Counter") as caught:
        decode(pickle.dumps(collections.Counter()), TimedObservation, "peer")
    assert caught.value.code == grpc.StatusCode.PERMISSION_DENIED


def test_a_class_that_customises_its_unpickling_cannot_be_allowed():
    @dataclass
    class Custom:
        value: int

        def __reduce__(self):
            return (print, ("ran",))

    with pytest.raises(TypeError, match="customises its unpickling"):
        allowing(Custom)


def test_instructions_map_the_camera_and_take_the_gripper_pixel_out_of_the_state():
    names = [*POSE, "gripper_px.x", "gripper_px.y"]
    config = RemotePolicyConfig(
        "emma", "p", features(names), 3, rename_map={"observation.images.front": NEEDS.camera_key}
    )
    spec = check_instructions(config, NEEDS)
    assert spec.camera == "front" and spec.image_shape == (48, 64, 3)
    assert spec.state_names == tuple(POSE)
    assert spec.gripper_names == ("gripper_px.x", "gripper_px.y")
    assert spec.actions_per_chunk == 3


@pytest.mark.parametrize(
    ("names", "camera", "needs", "match"),
    [
        (POSE, "image_0", NEEDS, "reports none; start emma-serve with --gripper-pixel=detector or none"),
        (
            [*POSE[:6], "gripper_px.x", "gripper_px.y"],
            "image_0",
            NEEDS,
            "the policy's state has 7 values, the client's robot 6",
        ),
        (POSE, "front", NEEDS, "the client's cameras are ['observation.images.front']"),
    ],
)
def test_instructions_that_do_not_fit_the_policy_are_refused(names, camera, needs, match):
    with pytest.raises(Refused, match=re.escape(match)):
        check_instructions(RemotePolicyConfig("emma", "p", features(names, camera), 1), needs)


def test_the_first_chunk_starts_at_the_observation_step_and_later_ones_after_it():
    """LeRobot's client executes only actions after its last executed step (the observation's timestep)."""
    observation = TimedObservation(timestamp=100.0, timestep=4, observation={})
    actions = torch.arange(6.0).reshape(3, 2)
    first = stamp_chunk(observation, actions, started=False, fps=5)
    later = stamp_chunk(observation, actions, started=True, fps=5)
    assert [a.timestep for a in first] == [4, 5, 6] and [a.timestep for a in later] == [5, 6, 7]
    assert [a.timestamp for a in first] == [100.0, 100.2, 100.4]
    assert torch.equal(torch.stack([a.action for a in later]), actions)
