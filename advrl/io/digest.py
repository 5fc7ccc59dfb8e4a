"""What a result depends on, as sha256 digests: the config, less what cannot change the result,
and the contents of the files it reads (policy, world model, scenario cache).

A job's digest keys both its resume (the attack's saved state) and `skip_finished` (its
``finished.json``): two runs with the same digest compute the same numbers, so one may stand for
the other; any other digest starts afresh. The keys that name input files are left out of the
config part and the files' contents go in instead: the same files under another path are the
same job, and a file changed in place is another.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from advrl.config.seconds import decisions
from advrl.io.atomic import sha256_file

# Keys that cannot change any result: bookkeeping, logging, checkpoint cadence, the processes that
# step the EOT simulators, the permission to run the code a stored config names.
INERT_KEYS = ("skip_finished", "logger", "attack.log_every", "attack.save_every", "attack.resume",
              "attack.eot.workers", "robustness.trust_policy_target")
# Keys that name input files: their contents are in the digest instead (`input digests`).
INPUT_KEYS = ("policy.checkpoint", "world_model.checkpoint", "scenario.cache_dir", "robustness.run_dir")

# Settings added after results were made without them: left out of the digest while they are off
# (the predicate on their value), so those results and saved attack states keep their digests.
OFF_WHEN = {"attack.stop": lambda v: isinstance(v, dict) and v.get("after_success") is None
            and v.get("patience") is None,
            "eval.margin": lambda v: v is True,  # on: what every result made before the switch did
            # null in a validated config, whose attack.T and attack.eot.start_shift hold the decisions
            "attack.horizon_s": lambda v: v is None, "attack.eot.start_shift_s": lambda v: v is None,
            "attack.queries": lambda v: v is None,  # null unless attack.mode=search
            "attack.view_gradient": lambda v: v is False,
            "attack.view.score": lambda v: v is False,  # the start's digits held, as before the key
            "attack.eot.nominal": lambda v: v is False,  # every condition drawn, as before the key
            # null for every member: each on attack.iterations
            "attack.ensemble_iterations": lambda v: isinstance(v, dict) and all(x is None for x in v.values())}
# Settings of one attack.mode only: left out of the digest under the other modes, which never read
# them (so results made before they existed keep their digests too)
MODE_ONLY = {"attack.search": ("search", "ensemble"), "attack.ensemble": ("ensemble",),
             "attack.ensemble_warm_start": ("ensemble",), "attack.ensemble_iterations": ("ensemble",),
             "attack.imagination": ("imagination", "ensemble"),
             "attack.view": ("imagination", "ensemble")}
# Spans in simulated seconds that results made before them spanned a fixed number of decisions:
# left out while they come to that many at the config's env.action_repeat (what the simulator steps)
DECISIONS_BEFORE = {"attack.eot.start_noise_s": 10}

# {config key that names the input: {file name: its digest, or None when the file is absent}}
InputDigests = dict[str, dict[str, "str | None"]]


def sha256_json(obj: Any) -> str:
    """sha256 of `obj` as canonical JSON (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def without_keys(d: dict, keys: Iterable[str]) -> dict:
    """A deep copy of the nested dict `d` without the dotted `keys` (absent ones are ignored)."""
    out = copy.deepcopy(d)
    for key in keys:
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return out


def config_digest(config: dict, leave_out: Iterable[str] = ()) -> str:
    """sha256 of a resolved config (a plain dict) without `INERT_KEYS`, `INPUT_KEYS`, `leave_out`,
    the `OFF_WHEN` settings that are off and the `MODE_ONLY` settings of another attack.mode."""
    off = [key for key, is_off in OFF_WHEN.items() if is_off(_value(config, key))]
    off += [key for key, modes in MODE_ONLY.items() if _value(config, "attack.mode") not in modes]
    repeat = _value(config, "env.action_repeat")
    off += [key for key, n in DECISIONS_BEFORE.items() if isinstance(repeat, int)
            and isinstance(_value(config, key), (int, float)) and decisions(_value(config, key), repeat) == n]
    return sha256_json(without_keys(config, (*INERT_KEYS, *INPUT_KEYS, *leave_out, *off)))


def _value(d: dict, key: str):
    """The value at the dotted `key` of the nested dict `d` (None when absent)."""
    for part in key.split("."):
        d = d.get(part) if isinstance(d, dict) else None
    return d


def job_digest(config_sha256: str, inputs: InputDigests) -> str:
    """The digest of everything a result depends on: the config's digest and its inputs' digests."""
    return sha256_json({"config": config_sha256, "inputs": inputs})


def file_digests(paths: Iterable[Path]) -> dict[str, str | None]:
    """{file name: sha256, or None when it is not there} for `paths`."""
    return {Path(p).name: sha256_file(p) if Path(p).is_file() else None for p in paths}


def changed_inputs(recorded: Any, now: InputDigests) -> list[str]:
    """The keys of `now` whose files differ from the `recorded` digests (or were not recorded)."""
    recorded = recorded if isinstance(recorded, dict) else {}
    return [key for key in sorted(set(now) | set(recorded)) if recorded.get(key) != now.get(key)]
