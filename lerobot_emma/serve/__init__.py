"""Serving a policy to robots: `emma-serve`, LeRobot's async inference protocol for `emma`.

- `wire`: the protocol's messages read as untrusted input (size limit, restricted unpickler, field checks).
- `server`: sessions per client, a batcher that runs one forward pass for the observations that arrive
  together, the gRPC service.
- `cli`: the `emma-serve` console script.
"""

from lerobot_emma.serve.server import EmmaPolicyServer, ServeConfig, ServedPolicy, start_server

__all__ = ["EmmaPolicyServer", "ServeConfig", "ServedPolicy", "start_server"]
