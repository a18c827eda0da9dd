"""`emma-serve`: an `emma` checkpoint behind LeRobot 0.6.1's async inference protocol, for several robots.

LeRobot's `RobotClient` works against it unchanged. What differs from LeRobot's own `PolicyServer`:

- Messages are read as untrusted input (`wire`): a size limit, a restricted unpickler, field checks. A
  refused message gets a gRPC status naming the problem, is logged, and ends that client's session; the
  server keeps serving the others.
- The server fixes the checkpoint, the device and the allowed client networks; a client that asks for
  another checkpoint or policy type is refused.
- One `Session` per client (gRPC peer), each with its own policy `RowState` (kept reasoning, queue,
  staleness, background stream): `Ready` starts that client's episode alone.
- One `Batcher` thread runs every forward pass: the observations that arrive together (within
  `batch_window_ms` of the first, by default one control period, from the clients that are stepping) go
  through one preprocessor call and one `predict_action_chunk`, each row with its client's state
  (`EmmaPolicy.bind_rows`).
- Chunk timesteps: LeRobot's client drops actions at or before the last one it executed, and its
  observation carries that step t. LeRobot's server stamps a chunk t, t+1, ..., so the first action of
  every later chunk is dropped (and a one-action chunk never executes). Here a session's first chunk starts
  at t and every later one at t + 1.
- LeRobot's joint-space similarity filter (skip an observation whose state moved less than 1) is not used:
  Bridge states are in metres and radians, so it would skip almost every observation. Observations of a
  timestep already predicted are skipped unless `must_go`, as in LeRobot.
"""

from __future__ import annotations

import ipaddress
import logging
import pickle
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent import futures
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, NoReturn

import grpc
import numpy as np
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import CHUNK_SIZE
from torch import Tensor

from lerobot_emma import schema
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.refresh import RowState
from lerobot_emma.serve.wire import (
    ClientSpec,
    PolicyNeeds,
    Refused,
    check_instructions,
    check_observation,
    decode,
    peer_address,
    receive_chunks,
)
from lerobot_emma.utils.images import squash

logger = logging.getLogger(__name__)
GRIPPER_PIXEL_SOURCES = ("robot", "detector", "none")
LOOPBACK = ("127.0.0.0/8", "::1/128")
REFUSALS_KEPT = 100


@dataclass
class ServeConfig:
    """`emma-serve`'s settings (its flags, `emma-serve --help`)."""

    policy_path: str  # the checkpoint served: a local folder or a Hub id
    policy_overrides: list[str] = field(default_factory=list)  # `--<field>=<value>` on its config
    device: str | None = None  # None: the checkpoint's own
    host: str = "127.0.0.1"
    port: int = 8080
    allow: tuple[str, ...] = LOOPBACK  # client networks allowed (CIDR)
    max_clients: int = 8
    max_batch: int = 8  # observations per forward pass
    # How long a batch waits for the other stepping clients; None: one control period (1000 / fps). A
    # stepping robot sends its next observation within one control tick of receiving its actions, so a
    # period gathers them all into one batch; a lone robot never waits (module docstring).
    batch_window_ms: float | None = None
    max_message_mb: float = 32.0
    fps: float = 5.0  # the robots' control rate: spaces a chunk's timestamps
    obs_queue_timeout: float = 2.0  # how long GetActions waits for a chunk before answering Empty
    # A client silent this long loses its session and its slot (a live RobotClient asks for actions at
    # least every `obs_queue_timeout`; a closed one says nothing, so silence is how it is seen to be gone).
    session_timeout_s: float = 10.0
    # Where the prompt's current gripper pixel comes from: the robot's gripper_px.x/y values, OWLv2 + SAM
    # on the server (`gripper.detector`), or nowhere (the prompt says none).
    gripper_pixel: str = "robot"
    workers: int = 16  # gRPC handler threads: two per client (its action and observation calls), and spare

    def __post_init__(self) -> None:
        if self.gripper_pixel not in GRIPPER_PIXEL_SOURCES:
            raise ValueError(
                f"gripper_pixel must be one of {GRIPPER_PIXEL_SOURCES}, got {self.gripper_pixel!r}"
            )
        if min(self.max_clients, self.max_batch, self.workers) < 1 or self.max_message_mb <= 0:
            raise ValueError("max_clients, max_batch, workers and max_message_mb must be positive")
        _ = self.networks  # a malformed network fails here, not on the first client

    @property
    def batch_window_s(self) -> float:
        return (1 / self.fps) if self.batch_window_ms is None else self.batch_window_ms / 1000

    @cached_property
    def networks(self) -> list[ipaddress.IPv4Network | ipaddress.IPv6Network]:
        """`allow` parsed."""
        return [ipaddress.ip_network(net, strict=False) for net in self.allow]


# --------------------------------------------------------------------------------------------- policy


class ServedPolicy:
    """The checkpoint with its processors: one batched step for rows of different clients."""

    def __init__(
        self,
        policy: EmmaPolicy,
        preprocessor: Any,
        postprocessor: Any,
        locate_gripper: Callable[[np.ndarray], tuple[float, float]] | None = None,
    ) -> None:
        self.policy = policy.eval()
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.locate_gripper = locate_gripper  # frame (H, W, 3) -> (x, y) fractions, NaN if not found
        config = policy.config
        image = config.input_features[config.camera_key]
        state = config.input_features.get(schema.STATE)
        self.image_hw = tuple(image.shape[-2:])
        self.needs = PolicyNeeds(
            camera_key=config.camera_key,
            state_dim=None if state is None else int(state.shape[0]),
            gripper_from_robot=locate_gripper is None,
        )

    @classmethod
    def load(cls, config: ServeConfig) -> ServedPolicy:
        """`EmmaPolicy.from_pretrained` with the overrides, its saved processors on `device`."""
        policy_config = PreTrainedConfig.from_pretrained(
            config.policy_path, cli_overrides=config.policy_overrides
        )
        if not isinstance(policy_config, EmmaConfig):
            raise ValueError(
                f"{config.policy_path} is a {policy_config.type!r} checkpoint; emma-serve serves emma"
            )
        if config.device:
            policy_config.device = config.device
        policy = EmmaPolicy.from_pretrained(config.policy_path, config=policy_config)
        policy.to(policy_config.device)
        device = {"device": policy_config.device}
        preprocessor, postprocessor = make_pre_post_processors(
            policy_config,
            pretrained_path=config.policy_path,
            preprocessor_overrides={"device_processor": device},
            postprocessor_overrides={"device_processor": {"device": "cpu"}},
        )
        return cls(policy, preprocessor, postprocessor, _gripper_locator(config.gripper_pixel))

    def step(self, rows: list[RowState], observations: list[tuple[ClientSpec, TimedObservation]]) -> Tensor:
        """(B, K, 7) unnormalised actions (K: the policy's chunk, 1 unless `execute_action_chunk`)."""
        batch = self.preprocessor(self._batch(observations))
        self.policy.bind_rows(rows)
        chunk = self.policy.predict_action_chunk(batch)  # (B, K, 7) normalised
        actions = [self.postprocessor(chunk[:, k]) for k in range(chunk.shape[1])]  # as lerobot-eval does
        return torch.stack(actions, dim=1).cpu()

    def _batch(self, observations: list[tuple[ClientSpec, TimedObservation]]) -> dict[str, Any]:
        """The raw observations as `lerobot-eval` hands them to the preprocessor: images float in [0, 1]
        (B, 3, H, W) at the policy's size, state (B, D) float32, the gripper pixel (B, 2), tasks."""
        images, states, pixels, tasks = [], [], [], []
        for spec, timed in observations:
            raw = timed.observation
            frame = raw[spec.camera]
            images.append(self._image(frame))
            states.append(torch.from_numpy(np.asarray([raw[n] for n in spec.state_names], dtype=np.float32)))
            pixels.append(self._gripper_pixel(spec, raw, frame))
            tasks.append(raw.get("task", ""))
        batch = {
            self.needs.camera_key: torch.stack(images),
            schema.GRIPPER_PX: torch.tensor(pixels, dtype=torch.float32),
            "task": tasks,
        }
        if self.needs.state_dim is not None:
            batch[schema.STATE] = torch.stack(states)
        return batch

    def _image(self, frame: np.ndarray) -> Tensor:
        """(3, H, W) float in [0, 1]; a frame of another size than the policy's is squashed to it as Bridge's
        frames were (`utils.images.squash`)."""
        frame = np.ascontiguousarray(squash(frame, *self.image_hw))
        return torch.from_numpy(frame).permute(2, 0, 1).contiguous().float() / 255

    def _gripper_pixel(self, spec: ClientSpec, raw: dict[str, Any], frame: np.ndarray) -> tuple[float, float]:
        """The robot's values where it reports them (`check_instructions` makes sure it does when there is
        no locator), else the server's locator on the frame."""
        if spec.gripper_names:
            return tuple(float(raw[name]) for name in spec.gripper_names)
        return self.locate_gripper(frame)


def _gripper_locator(source: str) -> Callable[[np.ndarray], tuple[float, float]] | None:
    """`robot`: None (the robot reports it); `none`: always NaN; `detector`: OWLv2 + SAM on each frame."""
    if source == "robot":
        return None
    if source == "none":
        return lambda frame: (float("nan"), float("nan"))
    from lerobot_emma.gripper.detector import OwlSamDetector

    detector = OwlSamDetector.from_pretrained()
    return lambda frame: tuple(float(v) for v in detector.detect(frame[None]).pixels[0])


# --------------------------------------------------------------------------------------------- sessions


@dataclass
class Session:
    """One client: its checked instructions, its policy state and the chunks waiting for `GetActions`."""

    peer: str
    spec: ClientSpec | None = None
    rows: RowState = field(default_factory=RowState)
    pending: TimedObservation | None = None  # the latest observation not yet stepped
    predicted: set[int] = field(default_factory=set)  # observation timesteps already stepped
    chunks: list[list[TimedAction]] = field(default_factory=list)
    started: bool = False  # its first chunk was made (later chunks start one step later)
    last_seen: float = field(default_factory=time.monotonic)
    last_step: float = 0.0  # when its last observation was stepped


class Batcher(threading.Thread):
    """Runs every forward pass, on the sessions' pending observations in batches (module docstring)."""

    def __init__(self, served: ServedPolicy, config: ServeConfig, sessions: dict[str, Session]) -> None:
        super().__init__(name="emma-serve-batcher", daemon=True)
        self.served, self.config, self.sessions = served, config, sessions
        self.lock = threading.Condition()  # guards `sessions` and every Session
        self.stopped = False
        self.batches = 0  # forward passes
        self.rows = 0  # observations stepped
        self.largest_batch = 0
        self.last_batch_s = 0.0

    def submit(self, session: Session, observation: TimedObservation) -> None:
        """Queue `observation` (replacing an older pending one of the same client), unless its timestep
        was stepped already and it is not `must_go`: LeRobot's client repeats its observation every control
        tick while it waits for actions."""
        with self.lock:
            session.last_seen = time.monotonic()
            if observation.must_go or observation.timestep not in session.predicted:
                session.pending = observation
                self.lock.notify_all()

    def stop(self) -> None:
        with self.lock:
            self.stopped = True
            self.lock.notify_all()

    def run(self) -> None:
        while True:
            batch = self._collect()
            if batch is None:
                return
            self._step(batch)

    def _collect(self) -> list[Session] | None:
        """Wait for a pending observation, then up to `batch_window_ms` for those of the other stepping
        clients; the sessions of one batch (at most `max_batch`)."""
        with self.lock:
            while not self.stopped and not self._waiting():
                self.lock.wait()
            if self.stopped:
                return None
            deadline = time.monotonic() + self.config.batch_window_s
            while (left := deadline - time.monotonic()) > 0 and not self._all_in():
                self.lock.wait(left)
            return self._waiting()[: self.config.max_batch]

    def _waiting(self) -> list[Session]:
        return [s for s in self.sessions.values() if s.pending is not None and s.spec is not None]

    def _all_in(self) -> bool:
        """Every client that is stepping (stepped within the last second, or two batches) has sent."""
        recent = time.monotonic() - max(1.0, 2 * self.last_batch_s)
        stepping = [s for s in self.sessions.values() if s.spec is not None and s.last_step >= recent]
        return len(self._waiting()) >= self.config.max_batch or all(s.pending is not None for s in stepping)

    def _step(self, sessions: list[Session]) -> None:
        with self.lock:
            observations = [(s.spec, s.pending) for s in sessions]
            for s in sessions:
                s.predicted.add(s.pending.timestep)  # its repeats, arriving during the step, are skipped
                s.pending = None
        start = time.monotonic()
        try:
            actions = self.served.step([s.rows for s in sessions], observations)
        except Exception:  # a failing step must not take the server down: the clients see no chunk
            logger.exception("emma-serve: the policy step failed for %s", [s.peer for s in sessions])
            return
        self.last_batch_s = time.monotonic() - start
        with self.lock:
            self.batches += 1
            self.rows += len(sessions)
            self.largest_batch = max(self.largest_batch, len(sessions))
            for session, (spec, observation), chunk in zip(sessions, observations, actions, strict=True):
                timed = stamp_chunk(
                    observation, chunk[: spec.actions_per_chunk], session.started, self.config.fps
                )
                session.chunks.append(timed)
                session.started = True
                session.last_step = time.monotonic()
            self.lock.notify_all()
        logger.debug(
            "emma-serve: batched %d client(s) in %.0f ms (batch %d)",
            len(sessions),
            1000 * self.last_batch_s,
            self.batches,
        )


def stamp_chunk(observation: TimedObservation, chunk: Tensor, started: bool, fps: float) -> list[TimedAction]:
    """The chunk's actions as `TimedAction`s for LeRobot's client, which drops every action at or before
    the step it last executed (the observation's timestep): a session's first chunk starts at that step,
    every later one at the next (module docstring)."""
    first = observation.timestep + (1 if started else 0)
    return [
        TimedAction(timestamp=observation.timestamp + i / fps, timestep=first + i, action=action)
        for i, action in enumerate(chunk)
    ]


# --------------------------------------------------------------------------------------------- gRPC


class EmmaPolicyServer(services_pb2_grpc.AsyncInferenceServicer):
    """The async inference service over `ServedPolicy`, one session per client."""

    def __init__(self, served: ServedPolicy, config: ServeConfig) -> None:
        self.served, self.config = served, config
        self.sessions: dict[str, Session] = {}
        self.batcher = Batcher(served, config, self.sessions)
        # (peer, code, reason) of the latest refusals, for tests and inspection; bounded, as refusals are
        # what a hostile client can make without end
        self.refusals: deque[tuple[str, grpc.StatusCode, str]] = deque(maxlen=REFUSALS_KEPT)

    def Ready(self, request: Any, context: grpc.ServicerContext) -> Any:
        peer = self._admitted(context)
        with self.batcher.lock:
            self._expire()
            if peer not in self.sessions and len(self.sessions) >= self.config.max_clients:
                self._refuse(
                    context,
                    peer,
                    Refused(
                        grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"the server serves at most {self.config.max_clients} clients",
                    ),
                    keep=True,
                )
            self.sessions[peer] = Session(peer)  # a new episode for this client alone
        logger.info("emma-serve: client %s ready (%d connected)", peer, len(self.sessions))
        return services_pb2.Empty()

    def SendPolicyInstructions(self, request: Any, context: grpc.ServicerContext) -> Any:
        peer = self._admitted(context)
        session = self._session(context, peer)
        try:
            instructions = decode(request.data, RemotePolicyConfig, peer)
            self._check_checkpoint(instructions)
            spec = check_instructions(instructions, self.served.needs)
        except Refused as refusal:
            self._refuse(context, peer, refusal)
        with self.batcher.lock:
            session.spec = spec
        logger.info("emma-serve: client %s: %s", peer, spec)
        return services_pb2.Empty()

    def SendObservations(self, request_iterator: Any, context: grpc.ServicerContext) -> Any:
        peer = self._admitted(context)
        session = self._session(context, peer)
        try:
            data = self._receive(request_iterator, context)
            observation = decode(data, TimedObservation, peer)
            if session.spec is None:
                raise Refused(
                    grpc.StatusCode.FAILED_PRECONDITION, "observation before SendPolicyInstructions"
                )
            check_observation(observation, session.spec)
        except Refused as refusal:
            self._refuse(context, peer, refusal)
        self.batcher.submit(session, observation)
        return services_pb2.Empty()

    def GetActions(self, request: Any, context: grpc.ServicerContext) -> Any:
        peer = self._admitted(context)
        session = self._session(context, peer)
        deadline = time.monotonic() + self.config.obs_queue_timeout
        with self.batcher.lock:
            session.last_seen = time.monotonic()
            while not session.chunks and (left := deadline - time.monotonic()) > 0 and context.is_active():
                self.batcher.lock.wait(left)
            if not session.chunks:
                return services_pb2.Empty()
            chunk = session.chunks.pop(0)
        return services_pb2.Actions(data=pickle.dumps(chunk))

    # --- checks --------------------------------------------------------------------------------------

    def _admitted(self, context: grpc.ServicerContext) -> str:
        """The client's peer id, if its address is in `allow` (unix sockets are local: always)."""
        peer = context.peer()
        address = peer_address(peer)
        if address is not None and not any(address in network for network in self.config.networks):
            self._refuse(
                context,
                peer,
                Refused(grpc.StatusCode.PERMISSION_DENIED, f"client address {address} is not in --allow"),
                keep=True,
            )
        return peer

    def _session(self, context: grpc.ServicerContext, peer: str) -> Session:
        with self.batcher.lock:
            session = self.sessions.get(peer)
        if session is None:
            self._refuse(
                context,
                peer,
                Refused(
                    grpc.StatusCode.FAILED_PRECONDITION, "no session: call Ready, then SendPolicyInstructions"
                ),
                keep=True,
            )
        return session

    def _check_checkpoint(self, instructions: RemotePolicyConfig) -> None:
        if instructions.policy_type != EmmaPolicy.name:
            raise Refused(
                grpc.StatusCode.PERMISSION_DENIED,
                f"this server serves policy type {EmmaPolicy.name!r}, not {instructions.policy_type!r}",
            )
        if not _same_checkpoint(instructions.pretrained_name_or_path, self.config.policy_path):
            raise Refused(
                grpc.StatusCode.PERMISSION_DENIED,
                f"this server serves {self.config.policy_path}, "
                f"not {instructions.pretrained_name_or_path!r}; "
                "the server, not the client, chooses the checkpoint",
            )

    def _receive(self, request_iterator: Any, context: grpc.ServicerContext) -> bytes:
        """The message's bytes; a client that went away mid-message is CANCELLED (gRPC either raises or
        just ends its stream then), a stream that ends otherwise before TRANSFER_END is truncated."""
        broke_off = Refused(grpc.StatusCode.CANCELLED, "the client broke off the message mid-stream")
        try:
            return receive_chunks(request_iterator, int(self.config.max_message_mb * 2**20))
        except grpc.RpcError:
            raise broke_off from None
        except Refused:
            if not context.is_active():
                raise broke_off from None
            raise

    def _refuse(
        self, context: grpc.ServicerContext, peer: str, refusal: Refused, keep: bool = False
    ) -> NoReturn:
        """Log, end the client's session (unless `keep`: it has none to end) and abort the call."""
        logger.warning("emma-serve: refused %s: %s (%s)", peer, refusal.reason, refusal.code.name)
        with self.batcher.lock:
            self.refusals.append((peer, refusal.code, refusal.reason))
            if not keep:
                self.sessions.pop(peer, None)
        context.abort(refusal.code, refusal.reason)
        raise AssertionError("grpc's abort returned")  # it raises; this keeps the type checkers right

    def _expire(self) -> None:
        """Drop the sessions silent for `session_timeout_s` (call under the lock)."""
        cutoff = time.monotonic() - self.config.session_timeout_s
        for peer in [p for p, s in self.sessions.items() if s.last_seen < cutoff]:
            logger.info("emma-serve: client %s timed out", peer)
            del self.sessions[peer]


def _same_checkpoint(asked: Any, served: str) -> bool:
    """Whether the client's `pretrained_name_or_path` names the served checkpoint (a Hub id, or a folder
    however it is spelled)."""
    if not isinstance(asked, str):
        return False
    if asked == served:
        return True
    asked_path, served_path = Path(asked).expanduser(), Path(served).expanduser()
    return asked_path.exists() and served_path.exists() and asked_path.resolve() == served_path.resolve()


@dataclass
class Running:
    """A started `emma-serve`: the gRPC server, the service and the port it bound."""

    server: grpc.Server
    service: EmmaPolicyServer
    port: int

    def stop(self, grace: float | None = 1.0) -> None:
        self.server.stop(grace).wait()
        self.service.batcher.stop()
        self.service.batcher.join()


def start_server(config: ServeConfig, served: ServedPolicy | None = None) -> Running:
    """Load the policy (unless given), start the batcher and the gRPC server on `host:port` (0: any free
    port, see `Running.port`)."""
    served = served or ServedPolicy.load(config)
    service = EmmaPolicyServer(served, config)
    limit = CHUNK_SIZE + 2**20  # one chunk of LeRobot's transfer; whole messages: `receive_chunks`
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=config.workers),
        options=[("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit)],
    )
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(service, server)
    port = server.add_insecure_port(f"{config.host}:{config.port}")
    if not port:
        raise OSError(f"emma-serve could not bind {config.host}:{config.port}")
    service.batcher.start()
    server.start()
    logger.info("emma-serve: serving %s on %s:%d", config.policy_path, config.host, port)
    return Running(server, service, port)
