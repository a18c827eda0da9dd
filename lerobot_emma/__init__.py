"""lerobot_emma: Emma-X as a LeRobot plugin.

Importing the package registers the `emma` policy config with LeRobot (`--policy.type=emma`). The data
stages (`lerobot_emma.labels`, `lerobot_emma.bridge`) use only numpy and friends themselves.
"""

from lerobot_emma.envs import SimplerBridgeEnvConfig  # registers --env.type=simpler_bridge
from lerobot_emma.policy.configuration_emma import EmmaConfig

__all__ = ["EmmaConfig", "SimplerBridgeEnvConfig"]
__version__ = "0.1.0"
