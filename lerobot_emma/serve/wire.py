"""LeRobot 0.6.1's async inference messages, read as untrusted input.

The protocol pickles two dataclasses: the client's `RemotePolicyConfig` (once, `SendPolicyInstructions`)
and a `TimedObservation` per observation (`SendObservations`, in chunks). LeRobot's own server calls
`pickle.loads` on both, so anyone who reaches its port runs code on it. Here every message is:

1. reassembled with a limit on its whole size (`receive_chunks`);
2. unpickled by the project's restricted unpickler (`utils.safe_pickle`) allowing only those two classes,
   numpy arrays and builtin containers (`decode`);
3. checked field by field against what the client declared and the policy needs (`check_instructions`,
   `check_observation`).

Anything else raises `Refused`, which carries the gRPC status the server answers with.
"""

from __future__ import annotations

import io
import math
import pickle
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from ipaddress import IPv4Address, IPv6Address, ip_address
from typing import Any
from urllib.parse import unquote

import grpc
import numpy as np
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.transport import services_pb2

from lerobot_emma import schema
from lerobot_emma.utils.safe_pickle import UnsafePickleError, allowing, safe_loads

PROTOCOL_CLASSES = allowing(RemotePolicyConfig, TimedObservation)
STATE_KEY = "observation.state"
IMAGE_PREFIX = "observation.images."
MAX_TASK_CHARS = 2000
TransferState = services_pb2.TransferState


class Refused(Exception):
    """A message the server will not act on; `code` is the gRPC status it answers with."""

    def __init__(self, code: grpc.StatusCode, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


def receive_chunks(messages: Iterable[Any], limit_bytes: int) -> bytes:
    """One message of LeRobot's chunked transfer (BEGIN, MIDDLE..., END; or END alone) as bytes.

    Refuses a message over `limit_bytes` as soon as it is (RESOURCE_EXHAUSTED), an unknown transfer state,
    and a stream that ends before TRANSFER_END (INVALID_ARGUMENT: truncated).
    """
    buffer = io.BytesIO()
    for message in messages:
        if message.transfer_state == TransferState.TRANSFER_BEGIN:
            buffer = io.BytesIO()
        elif message.transfer_state not in (TransferState.TRANSFER_MIDDLE, TransferState.TRANSFER_END):
            raise Refused(
                grpc.StatusCode.INVALID_ARGUMENT, f"unknown transfer state {message.transfer_state}"
            )
        if buffer.tell() + len(message.data) > limit_bytes:
            raise Refused(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"message over the server's limit of {limit_bytes / 2**20:.1f} MiB (--max-message-mb)",
            )
        buffer.write(message.data)
        if message.transfer_state == TransferState.TRANSFER_END:
            return buffer.getvalue()
    raise Refused(
        grpc.StatusCode.INVALID_ARGUMENT, f"truncated message: the stream ended after {buffer.tell()} bytes"
    )


def peer_address(peer: str) -> IPv4Address | IPv6Address | None:
    """The IP address of a gRPC peer (`ipv4:127.0.0.1:5000`, `ipv6:%5B::1%5D:5000`, gRPC URL-quotes the
    brackets); None for a unix socket, which is local."""
    kind, _, rest = peer.partition(":")
    if kind not in ("ipv4", "ipv6"):
        return None
    return ip_address(unquote(rest).rsplit(":", 1)[0].strip("[]"))


def decode(data: bytes, expected: type, peer: str) -> Any:
    """Unpickle `data` allowing only the protocol's classes; it must be an `expected` instance."""
    try:
        value = safe_loads(data, peer, PROTOCOL_CLASSES)
    except UnsafePickleError as e:
        raise Refused(grpc.StatusCode.PERMISSION_DENIED, str(e)) from None
    except pickle.UnpicklingError as e:
        raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
    if type(value) is not expected:
        raise Refused(
            grpc.StatusCode.INVALID_ARGUMENT, f"expected a {expected.__name__}, got {type(value).__name__}"
        )
    return value


@dataclass(frozen=True)
class PolicyNeeds:
    """What the served policy reads from an observation."""

    camera_key: str  # e.g. observation.images.image_0
    state_dim: int | None  # None: the policy takes no state
    gripper_from_robot: bool  # the gripper pixel comes from the robot's gripper_px.x/y values


@dataclass(frozen=True)
class ClientSpec:
    """A client's checked instructions: how to read its observations."""

    camera: str  # the raw observation's key of the policy's camera
    image_shape: tuple[int, int, int]  # (H, W, 3) as the client declared it
    state_names: tuple[str, ...]  # raw keys of the policy's state, in order
    gripper_names: tuple[str, ...]  # raw keys of the gripper pixel (x, y), or ()
    actions_per_chunk: int


def check_instructions(config: RemotePolicyConfig, needs: PolicyNeeds) -> ClientSpec:
    """The client's features, chunk size and rename map, checked against what the policy reads.

    (Which checkpoint and policy type the client asked for is the server's check: it alone knows its own.)
    """
    chunk = config.actions_per_chunk
    if type(chunk) is not int or chunk < 1:
        raise _invalid(f"actions_per_chunk must be an int >= 1, got {chunk!r}")
    rename = _string_map(config.rename_map, "rename_map")
    features = config.lerobot_features
    if not isinstance(features, dict):
        raise _invalid(f"lerobot_features must be a dict, got {type(features).__name__}")
    cameras = {
        rename.get(key, key): (key.removeprefix(IMAGE_PREFIX), _image_shape(key, spec))
        for key, spec in features.items()
        if isinstance(key, str) and key.startswith(IMAGE_PREFIX)
    }
    if needs.camera_key not in cameras:
        raise _invalid(
            f"the policy reads {needs.camera_key}, but the client's cameras are {sorted(cameras)} "
            "(after rename_map); name the robot's camera so, or send a rename_map"
        )
    camera, image_shape = cameras[needs.camera_key]
    names = _state_names(features.get(STATE_KEY))
    gripper = tuple(name for name in schema.ROBOT_GRIPPER_PX if name in names)
    if needs.gripper_from_robot and len(gripper) != 2:
        raise _invalid(
            f"the server reads the gripper pixel from the robot ({', '.join(schema.ROBOT_GRIPPER_PX)}), but "
            "the client's robot reports none; start emma-serve with --gripper-pixel=detector or none"
        )
    state = tuple(name for name in names if name not in schema.ROBOT_GRIPPER_PX)
    if needs.state_dim is not None and len(state) != needs.state_dim:
        raise _invalid(f"the policy's state has {needs.state_dim} values, the client's robot {len(state)}")
    return ClientSpec(camera, image_shape, state, gripper if needs.gripper_from_robot else (), chunk)


def check_observation(observation: TimedObservation, spec: ClientSpec) -> None:
    """Every field of a `TimedObservation` has the type and shape the client declared."""
    if type(observation.timestep) is not int or observation.timestep < 0:
        raise _invalid(f"timestep must be an int >= 0, got {observation.timestep!r}")
    if not _is_real(observation.timestamp) or type(observation.must_go) is not bool:
        raise _invalid("timestamp must be a real number and must_go a bool")
    raw = observation.observation
    if not isinstance(raw, dict):
        raise _invalid(f"the observation must be a dict, got {type(raw).__name__}")
    image = raw.get(spec.camera)
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.shape != spec.image_shape:
        got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise _invalid(f"camera {spec.camera!r} must be a uint8 array of shape {spec.image_shape}, got {got}")
    for name in spec.state_names:
        if not (_is_real(raw.get(name)) and math.isfinite(raw[name])):
            raise _invalid(f"state value {name!r} must be a finite real number, got {raw.get(name)!r}")
    for name in spec.gripper_names:  # NaN: the robot did not find its gripper
        if not _is_real(raw.get(name)):
            raise _invalid(
                f"gripper pixel {name!r} must be a real number (NaN if unknown), got {raw.get(name)!r}"
            )
    task = raw.get("task", "")
    if not isinstance(task, str) or len(task) > MAX_TASK_CHARS:
        raise _invalid(f"the task must be a string of at most {MAX_TASK_CHARS} characters")


def _invalid(reason: str) -> Refused:
    return Refused(grpc.StatusCode.INVALID_ARGUMENT, reason)


def _is_real(value: Any) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)


def _string_map(value: Any, name: str) -> dict[str, str]:
    if not isinstance(value, Mapping) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in value.items()
    ):
        raise _invalid(f"{name} must map strings to strings")
    return dict(value)


def _image_shape(key: str, spec: Any) -> tuple[int, int, int]:
    shape = spec.get("shape") if isinstance(spec, dict) else None
    if not (isinstance(shape, tuple | list) and len(shape) == 3 and shape[2] == 3):
        raise _invalid(f"feature {key} must declare a (height, width, 3) shape, got {shape!r}")
    if not all(type(n) is int and 0 < n <= 8192 for n in shape):
        raise _invalid(f"feature {key} has an implausible shape {shape!r}")
    return tuple(shape)


def _state_names(spec: Any) -> tuple[str, ...]:
    if spec is None:
        return ()
    names = spec.get("names") if isinstance(spec, dict) else None
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
        raise _invalid(f"feature {STATE_KEY} must list its value names, got {names!r}")
    return tuple(names)
