"""`emma-serve`: serve one `emma` checkpoint to robots over LeRobot's async inference protocol.

    emma-serve --policy.path=outputs/train/emma_x/checkpoints/last/pretrained_model --port=8080 \\
        --policy.reasoning_refresh=background

The robot side is LeRobot's own client, unchanged:

    python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 --policy_type=emma \\
        --pretrained_name_or_path=<the same checkpoint> --robot.type=... --task="put carrot on plate" \\
        --actions_per_chunk=1

`--policy.<field>=<value>` overrides the checkpoint's config, as with `lerobot-eval`. docs/policy.md
("Run it on a robot") has the security model and a WidowX recipe.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading

from lerobot_emma.serve.server import GRIPPER_PIXEL_SOURCES, LOOPBACK, ServeConfig, start_server

POLICY_PREFIX = "--policy."


def parse_args(argv: list[str] | None = None) -> ServeConfig:
    """`--policy.path` and `--policy.<field>` overrides, then the server's own flags."""
    parser = argparse.ArgumentParser(prog="emma-serve", description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--policy.path", dest="policy_path", required=True, help="checkpoint folder or Hub id to serve")
    add("--device", default=None, help="inference device (default: the checkpoint's, e.g. cuda)")
    add("--host", default="127.0.0.1", help="address to bind; 0.0.0.0 exposes the port to the network")
    add("--port", type=int, default=8080, help="port to bind (0: any free port)")
    add("--allow", default=",".join(LOOPBACK), help="comma-separated client networks allowed (CIDR)")
    add("--max-clients", type=int, default=8, help="robots served at once")
    add("--max-batch", type=int, default=8, help="observations per forward pass")
    add(
        "--batch-window-ms",
        type=float,
        default=None,
        help="how long a batch waits for the other stepping robots (default: one control period, 1000/fps)",
    )
    add("--max-message-mb", type=float, default=32.0, help="largest observation message accepted")
    add(
        "--fps",
        type=float,
        default=5.0,
        help="the robots' control rate (the spacing of a chunk's timestamps)",
    )
    add("--obs-queue-timeout", type=float, default=2.0, help="seconds GetActions waits for a chunk")
    add("--session-timeout-s", type=float, default=10.0, help="a silent client loses its session after this")
    add(
        "--gripper-pixel",
        choices=GRIPPER_PIXEL_SOURCES,
        default="robot",
        help="the prompt's gripper pixel: the robot's gripper_px.x/y values, OWLv2 + SAM here, or none",
    )
    add("-v", "--verbose", action="store_true", help="log every batch")
    args, rest = parser.parse_known_args(argv)
    unknown = [flag for flag in rest if not flag.startswith(POLICY_PREFIX)]
    if unknown:
        parser.error(f"unrecognised arguments: {' '.join(unknown)}")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("lerobot_emma.serve").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    return ServeConfig(
        policy_path=args.policy_path,
        policy_overrides=["--" + flag.removeprefix(POLICY_PREFIX) for flag in rest],
        device=args.device,
        host=args.host,
        port=args.port,
        allow=tuple(net.strip() for net in args.allow.split(",") if net.strip()),
        max_clients=args.max_clients,
        max_batch=args.max_batch,
        batch_window_ms=args.batch_window_ms,
        max_message_mb=args.max_message_mb,
        fps=args.fps,
        obs_queue_timeout=args.obs_queue_timeout,
        session_timeout_s=args.session_timeout_s,
        gripper_pixel=args.gripper_pixel,
    )


def main(argv: list[str] | None = None) -> None:
    config = parse_args(argv)
    running = start_server(config)
    print(
        f"emma-serve: serving {config.policy_path} on {config.host}:{running.port} (Ctrl-C stops)", flush=True
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with contextlib.suppress(KeyboardInterrupt):
        stop.wait()
    running.stop()


if __name__ == "__main__":
    main()
