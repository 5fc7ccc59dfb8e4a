"""advrl: targeted physical adversarial attacks on deep-RL driving agents.

Importing the package registers ``advrl/CarRacing-v0`` with gymnasium.
"""

from advrl.envs import register_envs

__version__ = "0.1.0"

register_envs()
