"""Simulation environments for `lerobot-eval`, the sim as a LeRobot robot, a scripted expert and a demo
recorder.

Importing this package registers `--env.type=simpler_bridge` (ManiSkill3 BridgeData V2 twins) and
`--robot.type=simpler_bridge` (the same twins behind LeRobot's `Robot`) with LeRobot; the simulator itself
is imported only when an env is built.
"""

from lerobot_emma.envs.sim_robot import SimplerBridgeRobot, SimplerBridgeRobotConfig
from lerobot_emma.envs.simpler_bridge import TASKS, SimplerBridgeEnvConfig, resolve_task

__all__ = [
    "TASKS",
    "SimplerBridgeEnvConfig",
    "SimplerBridgeRobot",
    "SimplerBridgeRobotConfig",
    "resolve_task",
]
