"""Hostile and broken input over real gRPC: each gets a clear refusal, its code never runs, and the server
keeps serving LeRobot's `RobotClient`."""

from __future__ import annotations

import os
import pickle
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from lerobot.async_inference.helpers import (
    RemotePolicyConfig,
    TimedObservation,
    map_robot_keys_to_lerobot_features,
)
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from serve_fixtures import ScriptedRobot, ScriptedRobotConfig, drive, running_server, write_tiny_checkpoint

TransferState = services_pb2.TransferState


@pytest.fixture(scope="module")
def checkpoint(llama2_tokenizer_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_checkpoint(tmp_path_factory.mktemp("serve") / "tiny", llama2_tokenizer_model)


class RunsCode:
    """A pickle that, loaded by `pickle.loads`, runs a shell command (here: it touches `marker`)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def connect(port: int) -> services_pb2_grpc.AsyncInferenceStub:
    """A raw client on a connection of its own (another peer than any other in this process)."""
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=[("grpc.use_local_subchannel_pool", 1)])
    return services_pb2_grpc.AsyncInferenceStub(channel)


def instructions(checkpoint: Path, **changes) -> bytes:
    robot = ScriptedRobot(ScriptedRobotConfig())
    fields = {
        "policy_type": "emma",
        "pretrained_name_or_path": str(checkpoint),
        "lerobot_features": map_robot_keys_to_lerobot_features(robot),
        "actions_per_chunk": 1,
        **changes,
    }
    return pickle.dumps(RemotePolicyConfig(**fields))


def observation(**changes) -> bytes:
    raw = ScriptedRobot(ScriptedRobotConfig()).get_observation()
    raw["task"] = "put carrot on plate"
    raw.update(changes)
    return pickle.dumps(TimedObservation(timestamp=time.time(), timestep=0, observation=raw, must_go=True))


def ready(stub: services_pb2_grpc.AsyncInferenceStub, checkpoint: Path) -> None:
    stub.Ready(services_pb2.Empty())
    stub.SendPolicyInstructions(services_pb2.PolicySetup(data=instructions(checkpoint)))


def send(stub: services_pb2_grpc.AsyncInferenceStub, data: bytes) -> None:
    stub.SendObservations(send_bytes_in_chunks(data, services_pb2.Observation))


def refused(call, code: grpc.StatusCode, match: str) -> None:
    with pytest.raises(grpc.RpcError) as caught:
        call()
    assert caught.value.code() == code, caught.value.details()
    assert match in caught.value.details(), caught.value.details()


def still_serves(port: int, checkpoint: Path) -> None:
    robot, _ = drive(port, checkpoint, ScriptedRobotConfig(seed=1), 2, timeout_s=60)
    assert len(robot.actions) >= 2


def test_a_pickle_that_runs_code_is_refused_and_never_runs(checkpoint: Path, tmp_path: Path):
    with running_server(checkpoint) as server:
        stub = connect(server.port)
        stub.Ready(services_pb2.Empty())
        evil = pickle.dumps(RunsCode(tmp_path / "instructions_ran"))
        refused(
            lambda: stub.SendPolicyInstructions(services_pb2.PolicySetup(data=evil)),
            grpc.StatusCode.PERMISSION_DENIED,
            "refused to load global posix.system",
        )
        ready(stub, checkpoint)
        evil = pickle.dumps(RunsCode(tmp_path / "observation_ran"))
        refused(lambda: send(stub, evil), grpc.StatusCode.PERMISSION_DENIED, "posix.system")
        inside = observation(image_0=RunsCode(tmp_path / "nested_ran"))  # the payload inside a valid message
        ready(stub, checkpoint)
        refused(lambda: send(stub, inside), grpc.StatusCode.PERMISSION_DENIED, "posix.system")
        still_serves(server.port, checkpoint)
        assert [code for _, code, _ in server.service.refusals] == [grpc.StatusCode.PERMISSION_DENIED] * 3
    assert list(tmp_path.iterdir()) == []  # no payload ran


def test_a_truncated_message_is_refused(checkpoint: Path):
    data = observation()
    with running_server(checkpoint) as server:
        stub = connect(server.port)
        ready(stub, checkpoint)
        begin = services_pb2.Observation(transfer_state=TransferState.TRANSFER_BEGIN, data=data[:100])
        refused(lambda: stub.SendObservations(iter([begin])), grpc.StatusCode.INVALID_ARGUMENT, "truncated")
        ready(stub, checkpoint)
        cut = services_pb2.Observation(transfer_state=TransferState.TRANSFER_END, data=data[:-10])
        refused(
            lambda: stub.SendObservations(iter([cut])), grpc.StatusCode.INVALID_ARGUMENT, "corrupt pickle"
        )
        still_serves(server.port, checkpoint)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"image_0": np.zeros((64, 64, 3), np.float32)}, "must be a uint8 array of shape (64, 64, 3)"),
        ({"image_0": np.zeros((32, 64, 3), np.uint8)}, "got uint8 (32, 64, 3)"),
        ({"x": float("nan")}, "'x' must be a finite real number"),
        ({"gripper_px.x": "left"}, "'gripper_px.x' must be a real number"),
        ({"task": 7}, "the task must be a string"),
    ],
)
def test_an_observation_of_the_wrong_shape_or_type_is_refused(checkpoint: Path, change: dict, match: str):
    with running_server(checkpoint) as server:
        stub = connect(server.port)
        ready(stub, checkpoint)
        refused(lambda: send(stub, observation(**change)), grpc.StatusCode.INVALID_ARGUMENT, match)
        refused(lambda: send(stub, observation()), grpc.StatusCode.FAILED_PRECONDITION, "no session")
        still_serves(server.port, checkpoint)


def test_a_message_over_the_limit_is_refused(checkpoint: Path):
    with running_server(checkpoint, max_message_mb=1) as server:
        stub = connect(server.port)
        ready(stub, checkpoint)
        refused(
            lambda: send(stub, b"\0" * (3 * 2**20)),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "over the server's limit",
        )
        still_serves(server.port, checkpoint)


def test_a_client_asking_for_another_checkpoint_or_policy_is_refused(checkpoint: Path, tmp_path: Path):
    with running_server(checkpoint) as server:
        stub = connect(server.port)
        for changes, match in (
            ({"pretrained_name_or_path": "someone/other-policy"}, "the server, not the client, chooses"),
            ({"pretrained_name_or_path": str(tmp_path)}, "the server, not the client, chooses"),
            ({"policy_type": "act"}, "serves policy type 'emma', not 'act'"),
            ({"actions_per_chunk": 0}, "actions_per_chunk must be an int >= 1"),
        ):
            stub.Ready(services_pb2.Empty())
            setup = services_pb2.PolicySetup(data=instructions(checkpoint, **changes))
            code = (
                grpc.StatusCode.INVALID_ARGUMENT if "actions" in match else grpc.StatusCode.PERMISSION_DENIED
            )
            refused(lambda setup=setup: stub.SendPolicyInstructions(setup), code, match)
        spelled_otherwise = str(checkpoint.parent / ".." / checkpoint.parent.name / checkpoint.name)
        stub.Ready(services_pb2.Empty())
        setup = services_pb2.PolicySetup(
            data=instructions(checkpoint, pretrained_name_or_path=spelled_otherwise)
        )
        stub.SendPolicyInstructions(setup)  # the same folder: accepted
        still_serves(server.port, checkpoint)


def test_a_client_that_disconnects_mid_stream_is_dropped(checkpoint: Path):
    data = observation()
    sent = threading.Event()

    def first_chunk_then_hang() -> Iterator[services_pb2.Observation]:
        yield services_pb2.Observation(transfer_state=TransferState.TRANSFER_BEGIN, data=data[:100])
        sent.set()
        time.sleep(30)

    with running_server(checkpoint) as server:
        stub = connect(server.port)
        ready(stub, checkpoint)
        call = stub.SendObservations.future(first_chunk_then_hang())
        assert sent.wait(10)
        time.sleep(0.2)
        call.cancel()
        deadline = time.monotonic() + 10
        while not server.service.refusals and time.monotonic() < deadline:
            time.sleep(0.05)
        # CANCELLED where gRPC lets the server see the cancel; else its stream just ends: truncated
        [(_, code, reason)] = server.service.refusals
        assert code is grpc.StatusCode.CANCELLED or "truncated" in reason, (code, reason)
        assert len(server.service.sessions) == 0
        still_serves(server.port, checkpoint)


def test_a_client_outside_the_allowed_networks_is_refused(checkpoint: Path):
    with running_server(checkpoint, allow=("10.0.0.0/8",)) as server:
        stub = connect(server.port)
        refused(
            lambda: stub.Ready(services_pb2.Empty()), grpc.StatusCode.PERMISSION_DENIED, "is not in --allow"
        )
        assert server.service.sessions == {}
