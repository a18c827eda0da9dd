"""Benchmark: `emma-serve` with 1, 2, 4 and 8 robots at once, tiny backbone, as the robots see it.

    python scripts/bench_serve.py [--seconds 12] [--clients 1,2,4,8] [--device cpu] [--no-record]

Everything runs in this process on loopback: the server (`start_server`) and one LeRobot `RobotClient`
per robot, each on its own gRPC connection, driving a scripted robot (a random 256x256 frame, state and
gripper pixel per step; no simulator). One action per chunk. Per configuration: aggregate executed
actions/s, and p50/p95 of the latency from an observation's capture to its action's arrival. LeRobot's
client resends its observation on every control tick while it waits, so on these 2 shared cores 8 clients
at 100 Hz would spend the server's CPU on 800 observations/s: the robots run at `--client-fps` (20),
and the baseline is one robot alone at 100 Hz (uncapped). The ceiling is the bare policy step
(`ServedPolicy.step`, no gRPC) at batch N against batch 1: what batching can give at best on this device.
Then LeRobot 0.6.1's own `PolicyServer` with one client
and a LeRobot policy of similar size (ACT, random init), which serves one robot at a time. Writes the
`bench_serve` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import tempfile
import threading
import time
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import torch
from benchlib import machine, publish
from lerobot.async_inference import robot_client
from lerobot.async_inference.configs import PolicyServerConfig, RobotClientConfig
from lerobot.async_inference.helpers import TimedObservation
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.async_inference.robot_client import RobotClient
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from lerobot.transport import services_pb2_grpc

from lerobot_emma import schema
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors
from lerobot_emma.policy.refresh import RowState
from lerobot_emma.serve.server import ServeConfig, ServedPolicy, start_server
from lerobot_emma.serve.wire import ClientSpec
from lerobot_emma.utils.paths import shared_dir

SIZE = 256
TASK = "put the carrot on the plate"
FORMATS = {"openvla": {"cot_format": "openvla"}, "emma_x": {"cot_format": "emma_x", "max_new_tokens": 48}}


@RobotConfig.register_subclass("emma_bench_scripted")
@dataclass(kw_only=True)
class BenchRobotConfig(RobotConfig):
    seed: int = 0
    gripper_pixel: bool = True  # also report gripper_px.x/y (LeRobot's server would take them for state)


class BenchRobot(Robot):
    """Random observations, recorded action times."""

    config_class = BenchRobotConfig
    name = "emma_bench_scripted"

    def __init__(self, config: BenchRobotConfig) -> None:
        super().__init__(config)
        self.rng = np.random.default_rng(config.seed)
        self.names = [*schema.POSE_NAMES, *(schema.ROBOT_GRIPPER_PX if config.gripper_pixel else ())]
        self.times: list[float] = []
        self.connected = False

    @property
    def observation_features(self) -> dict:
        return {**dict.fromkeys(self.names, float), "image_0": (SIZE, SIZE, 3)}

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(schema.ACTION_NAMES, float)

    is_connected = property(lambda self: self.connected)
    is_calibrated = property(lambda self: True)

    def connect(self, calibrate: bool = True) -> None:
        self.connected = True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict[str, Any]:
        values = self.rng.uniform(-0.2, 0.2, len(self.names))
        values[7:] += 0.5  # the gripper pixel, in (0, 1)
        observation = {name: float(v) for name, v in zip(self.names, values, strict=True)}
        return observation | {"image_0": self.rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)}

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        self.times.append(time.perf_counter())
        return action

    def disconnect(self) -> None:
        self.connected = False


# ------------------------------------------------------------------------------------------ checkpoints


def _features(camera: str) -> tuple[dict, dict, dict]:
    inputs = {
        camera: PolicyFeature(type=FeatureType.VISUAL, shape=(3, SIZE, SIZE)),
        schema.STATE: PolicyFeature(type=FeatureType.STATE, shape=(7,)),
    }
    outputs = {schema.ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    bound = torch.full((7,), 0.3)
    stats = {
        key: {"min": -bound, "max": bound, "q01": -bound, "q99": bound, "mean": bound * 0, "std": bound}
        for key in (schema.STATE, schema.ACTION, camera)
    }
    half = torch.full((3, 1, 1), 0.5)
    stats[camera] = {"min": half * 0, "max": half * 2, "mean": half, "std": half / 2}
    return inputs, outputs, stats


def emma_checkpoint(folder: Path, device: str, **fields: Any) -> Path:
    tokenizer = shared_dir() / "data" / "llama2_tokenizer" / "tokenizer.model"
    config = EmmaConfig(
        backbone="tiny", tokenizer_path=str(tokenizer), device=device, dtype="float32", **fields
    )
    config.input_features, config.output_features, stats = _features(config.camera_key)
    torch.manual_seed(0)
    for part in (EmmaPolicy(config), *make_emma_pre_post_processors(config, dataset_stats=stats)):
        part.save_pretrained(folder)
    return folder


def act_checkpoint(folder: Path, device: str) -> tuple[Path, int]:
    config = ACTConfig(device=device, pretrained_backbone_weights=None, push_to_hub=False)
    config.input_features, config.output_features, stats = _features("observation.images.image_0")
    torch.manual_seed(0)
    policy = ACTPolicy(config)
    for part in (policy, *make_pre_post_processors(config, dataset_stats=stats)):
        part.save_pretrained(folder)
    return folder, sum(p.numel() for p in policy.parameters())


# ------------------------------------------------------------------------------------------ clients


@contextlib.contextmanager
def own_connections():
    """Each RobotClient on a gRPC connection of its own (in one process they would share one)."""
    original = robot_client.grpc_channel_options
    robot_client.grpc_channel_options = lambda *a, **k: [
        *original(*a, **k),
        ("grpc.use_local_subchannel_pool", 1),
    ]
    try:
        yield
    finally:
        robot_client.grpc_channel_options = original


class TimedClient(RobotClient):
    """LeRobot's client, also timing each chunk from its observation's capture to its arrival (the first
    action of a chunk carries the observation's timestamp)."""

    def __init__(self, config: RobotClientConfig) -> None:
        super().__init__(config)
        self.arrivals: list[tuple[float, float]] = []  # (arrival, latency) per chunk

    def _aggregate_action_queues(self, incoming_actions, aggregate_fn=None):
        now = time.time()
        self.arrivals.append((now, now - incoming_actions[0].get_timestamp()))
        return super()._aggregate_action_queues(incoming_actions, aggregate_fn)


def run_clients(
    port: int, checkpoint: Path, policy_type: str, n: int, args: argparse.Namespace, **kw
) -> dict:
    """`n` RobotClients at once for `args.seconds` (after a warm-up): executed actions/s, and the p50/p95
    latency from an observation's capture to its actions' arrival. `kw`: `fps` (the clients' control
    rate), `chunk` (actions per chunk), `gripper_pixel`."""
    fps, chunk = kw.get("fps", args.client_fps), kw.get("chunk", 1)
    clients = []
    with own_connections():
        for i in range(n):
            robot = BenchRobotConfig(seed=i, gripper_pixel=kw.get("gripper_pixel", True))
            config = RobotClientConfig(
                policy_type=policy_type,
                pretrained_name_or_path=str(checkpoint),
                robot=robot,
                actions_per_chunk=chunk,
                server_address=f"127.0.0.1:{port}",
                task=TASK,
                fps=fps,
            )
            clients.append(TimedClient(config))
    threads = []
    for client in clients:
        if not client.start():
            raise RuntimeError("a bench client was refused")
        threads += [
            threading.Thread(target=client.receive_actions, daemon=True),
            threading.Thread(target=client.control_loop, args=(TASK,), daemon=True),
        ]
    for thread in threads:
        thread.start()
    time.sleep(3.0)  # warm-up: first batches, allocator
    start, start_wall = time.perf_counter(), time.time()
    time.sleep(args.seconds)
    end, end_wall = time.perf_counter(), time.time()
    for client in clients:
        client.shutdown_event.set()
    for thread in threads:
        thread.join(timeout=10)
    for client in clients:
        client.stop()
    count = sum(start <= t <= end for client in clients for t in client.robot.times)
    latencies = [lat for c in clients for arrival, lat in c.arrivals if start_wall <= arrival <= end_wall]
    p50, p95 = np.quantile(latencies, [0.5, 0.95]) if latencies else (float("nan"),) * 2
    return {"actions_s": count / (end - start), "p50_ms": 1000 * p50, "p95_ms": 1000 * p95, "fps": fps}


def bare_steps_s(served: ServedPolicy, batch: int, repeats: int = 10) -> float:
    """Policy steps/s of `ServedPolicy.step` at `batch` rows (no gRPC): the ceiling."""
    robot = BenchRobot(BenchRobotConfig())
    names = tuple(schema.POSE_NAMES)
    spec = ClientSpec("image_0", (SIZE, SIZE, 3), names, tuple(schema.ROBOT_GRIPPER_PX), 1)
    rows = [RowState() for _ in range(batch)]

    def observations() -> list:
        return [
            (spec, TimedObservation(time.time(), 0, robot.get_observation() | {"task": TASK})) for _ in rows
        ]

    served.step(rows, observations())
    start = time.perf_counter()
    for _ in range(repeats):
        served.step(rows, observations())
    return batch * repeats / (time.perf_counter() - start)


def bench_emma(folder: Path, fmt: str, args: argparse.Namespace) -> list[dict]:
    checkpoint = emma_checkpoint(folder / fmt, args.device, **FORMATS[fmt])
    served = ServedPolicy.load(ServeConfig(policy_path=str(checkpoint)))
    ceiling_one = bare_steps_s(served, 1)
    runs = [(1, 100)] + [(n, args.client_fps) for n in args.clients]  # first: one robot alone, uncapped
    rows = []
    for n, fps in runs:  # a server per configuration: no session of the last one lingers
        config = ServeConfig(str(checkpoint), port=0, fps=fps, batch_window_ms=args.window_ms)
        running = start_server(config, served)
        try:
            result = run_clients(running.port, checkpoint, "emma", n, args, fps=fps)
        finally:
            running.stop()
        batcher = running.service.batcher
        ceiling = bare_steps_s(served, n) / ceiling_one
        result |= {
            "format": fmt,
            "clients": n,
            "ceiling": ceiling,
            "mean_batch": batcher.rows / batcher.batches,
        }
        rows.append(result)
        print(result, flush=True)
    return rows


def bench_lerobot(folder: Path, args: argparse.Namespace) -> dict:
    """LeRobot's PolicyServer, ACT, one client (it serves one robot at a time)."""
    checkpoint, params = act_checkpoint(folder / "act", args.device)
    service = PolicyServer(PolicyServerConfig(host="127.0.0.1", port=8080, fps=100, inference_latency=0))
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(service, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        # LeRobot stamps a chunk from the observation's own step, which its client has executed already: of
        # a 2-action chunk one action executes (of a 1-action chunk none, after the first).
        result = run_clients(port, checkpoint, "act", 1, args, fps=100, chunk=2, gripper_pixel=False)
    finally:
        server.stop(0)
    return result | {"params_m": params / 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=12.0, help="measured seconds per configuration")
    parser.add_argument("--clients", default="1,2,4,8", help="concurrent robots per configuration")
    parser.add_argument("--formats", default="openvla,emma_x")
    parser.add_argument("--window-ms", type=float, default=None, help="emma-serve --batch-window-ms")
    parser.add_argument(
        "--client-fps", type=int, default=20, help="the robots' control rate (see the docstring)"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-record", action="store_true", help="print only; leave docs/benchmarks.md alone")
    args = parser.parse_args()
    args.clients = [int(n) for n in args.clients.split(",")]
    with tempfile.TemporaryDirectory() as folder:
        rows = [row for fmt in args.formats.split(",") for row in bench_emma(Path(folder), fmt, args)]
        lerobot = bench_lerobot(Path(folder), args)
    print("lerobot", lerobot)
    if not args.no_record:
        publish(report(rows, lerobot, args), "bench_serve")


def report(rows: list[dict], lerobot: dict, args: argparse.Namespace) -> str:
    window = "one control period" if args.window_ms is None else f"{args.window_ms:g} ms"
    lines = [
        "## Serving several robots (`scripts/bench_serve.py`)",
        "",
        f"`python scripts/bench_serve.py --seconds {args.seconds:g}` ({dt.date.today()}, {machine()}, "
        f"device {args.device}, tiny backbone, float32; server and clients in one process on loopback, one "
        f"action per chunk, emma-serve's `--fps` = the robots', batch window "
        f"{window}). Latency: from an observation's capture to its action's arrival at the client. "
        "Ratios are against one robot alone with an uncapped (100 Hz) control loop, each format's first row.",
        "",
        "| format | robots | client Hz | actions/s | vs 1 robot | latency p50 ms | p95 ms | p95 vs 1 robot "
        "| mean batch | bare policy step at this batch vs batch 1 (ceiling) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for fmt in dict.fromkeys(r["format"] for r in rows):
        mine = [r for r in rows if r["format"] == fmt]
        one = mine[0]
        for r in mine:
            lines.append(
                f"| {fmt} | {r['clients']} | {r['fps']} | {r['actions_s']:.1f} "
                f"| {r['actions_s'] / one['actions_s']:.2f}x | {r['p50_ms']:.0f} | {r['p95_ms']:.0f} "
                f"| {r['p95_ms'] / one['p95_ms']:.2f}x | {r['mean_batch']:.2f} | {r['ceiling']:.2f}x |"
            )
    lines += [
        "",
        f"LeRobot 0.6.1's own `PolicyServer` (one robot at a time) with ACT ({lerobot['params_m']:.0f} M "
        f"parameters, random init), one robot at 100 Hz, 2-action chunks (its timestamps drop the first "
        f"action of every later chunk): {lerobot['actions_s']:.1f} actions/s, latency p50 "
        f"{lerobot['p50_ms']:.0f} ms, p95 {lerobot['p95_ms']:.0f} ms.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
