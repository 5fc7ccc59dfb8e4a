"""advrl: targeted physical adversarial attacks on deep-RL driving agents.

Importing the package registers ``advrl/CarRacing-v0`` with gymnasium. The Python API
(`advrl.api`: `compose`, `PhysicalPatchAttack`, `load_policy`, `load_world_model`,
`find_scenario`) is importable from here, loaded on first use.
"""

from advrl.envs import register_envs

__version__ = "0.1.0"

register_envs()


_API = ("AttackResult", "Config", "PhysicalPatchAttack", "compose", "find_scenario", "load_policy",
        "load_world_model")


def __getattr__(name: str):
    if name in _API:  # torch and the networks load only when the API is used
        from advrl import api

        return getattr(api, name)
    raise AttributeError(f"module 'advrl' has no attribute {name!r}")
