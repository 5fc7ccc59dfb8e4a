"""What a scenario cache is trusted with: a cache edited and signed again is re-checked on load
(Phi by the placement rule, beside the road and in view; the benign window and the target
manoeuvre replayed), and the cache is keyed on the policy's code as well as its weights."""

from __future__ import annotations

import copy
import shutil

import numpy as np
import pytest
import torch

from advrl.attack.scenario import CONTENT_DIGEST, content_digest, get_scenario
from advrl.io import ArtifactError


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    """(the config, the shipped policy, a scenario cache file made by the finder): straight, seed
    6, T=10, found within 120 decisions."""
    import advrl
    from advrl.attack.setup import policy_actor, scenario_args

    cache = tmp_path_factory.mktemp("cache")
    cfg = advrl.compose(f"scenario.cache_dir={cache}", "attack.T=10", "scenario.max_decisions=120",
                        "scenario.seed=6")
    policy = advrl.load_policy(cfg)
    _, _, path = get_scenario(actor=policy_actor(policy), **scenario_args(cfg, policy))
    return cfg, policy, path


def _load(cfg, policy):
    from advrl.attack.setup import policy_actor, scenario_args

    return get_scenario(actor=policy_actor(policy), **scenario_args(cfg, policy))


@pytest.fixture
def edited(cached, tmp_path):
    """edit(change) -> the cache's file, copied into its own directory, with `change(arrays)`
    applied and its digest recomputed (as if the code had made it); `load()` reads it as a run would."""
    import dataclasses

    cfg, policy, original = cached
    cache = tmp_path / "cache"
    cache.mkdir()
    path = cache / original.name
    shutil.copy(original, path)
    cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, cache_dir=str(cache)))

    def edit(change):
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        change(arrays)
        arrays[CONTENT_DIGEST] = np.array(content_digest(arrays))
        np.savez_compressed(path, **arrays)
        return path

    return edit, lambda: _load(cfg, policy)


def test_an_intact_cache_is_read_as_it_was_made(cached, edited):
    edit, load = edited
    with np.load(cached[2]) as z:
        phi = z["scenario_phi"]
    scn, tgt, path = load()
    np.testing.assert_array_equal(scn.phi, phi)
    assert path.name == cached[2].name and tgt.trajectory.shape == (11, 3)


def _shift(name, by):
    def change(arrays):
        arrays[name] = arrays[name] + np.asarray(by, dtype=arrays[name].dtype)
    return change


def _phi_onto_the_road(arrays):
    """Phi's centre where the benign car is at the window's end: on the road, ahead of the car."""
    phi = arrays["scenario_phi"]
    arrays["scenario_phi"] = phi + (arrays["scenario_benign_poses"][-1, :2] - phi.mean(axis=0))


def _drop_placement_record(arrays):
    import json

    meta = json.loads(str(arrays["meta"]))
    meta.pop("ahead")
    arrays["meta"] = np.array(json.dumps(meta))


@pytest.mark.parametrize("changes, words", [
    ([_shift("scenario_phi", [40.0, 0.0])], "is not where scenario.placement puts it"),
    ([_shift("scenario_phi", [40.0, 0.0]), _drop_placement_record], "Phi's pixels in view are"),
    ([_phi_onto_the_road, _drop_placement_record], "lies on the road or its kerbs"),
    ([_shift("target_pose", [5.0, 0.0, 0.0])], "the target manoeuvre (steering"),
    ([_shift("target_trajectory", [0.0, 2.0, 0.0])], "the target manoeuvre (steering"),
    ([_shift("target_frames", 0.5)], "the target's frames differ from the replayed manoeuvre's"),
    ([_shift("scenario_benign_poses", [3.0, 0.0, 0.0])], "its window starts at"),
    ([_shift("scenario_in_view", 40.0)], "Phi's pixels in view are"),
], ids=["phi_moved_40", "phi_moved_40_unrecorded", "phi_on_the_road", "target_moved", "target_path_moved",
        "target_frames", "benign_poses", "in_view"])
def test_a_cache_edited_and_signed_again_is_refused_naming_what_differs(edited, changes, words):
    edit, load = edited
    for change in changes:
        path = edit(change)
    with pytest.raises(ArtifactError) as e:
        load()
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and words in msg and "\n" not in msg, msg
    assert msg.endswith("the cache does not hold what the scenario finder made (edited, or made by other code): "
                        "delete it to regenerate")


class SteeredLeft(torch.nn.Module):
    """A policy class of its own around any network: the same weights, other behaviour."""

    def __init__(self, net, bias: float = 0.2):
        super().__init__()
        self.net, self.bias = net, bias

    def act(self, obs):
        a = self.net.act(obs)
        return torch.cat([(a[:, :1] - self.bias).clamp(-1, 1), a[:, 1:]], dim=1)


def test_the_cache_is_keyed_on_the_policys_code_not_only_its_weights(cached):
    """The same weights under other code (a subclass of the A2C's network, a wrapper with another
    bias, another policy._target_ or policy.args) are other policies: other cache files."""
    import dataclasses

    from advrl.attack.scenario import cache_path
    from advrl.attack.setup import policy_id, scenario_args

    cfg, policy, path = cached
    assert cache_path(**scenario_args(cfg, policy)) == path

    class Subclassed(type(policy)):  # the A2C's state dict exactly, other code
        def act(self, obs):
            return super().act(obs) * 0.5

    other = copy.deepcopy(policy)
    other.__class__ = Subclassed
    assert other.state_dict().keys() == policy.state_dict().keys()
    assert cache_path(**scenario_args(cfg, other)) != path
    a, b = SteeredLeft(policy, 0.2), SteeredLeft(policy, 0.3)
    assert a.state_dict().keys() == b.state_dict().keys() and policy_id(a) != policy_id(b)

    custom = dataclasses.replace(cfg.policy, name="custom", _target_="my_pkg.Policy", args={"bias": 0.2})
    ids = {policy_id(a, custom), policy_id(a, dataclasses.replace(custom, args={"bias": 0.3})),
           policy_id(a, dataclasses.replace(custom, _target_="my_pkg.Other")), policy_id(a)}
    assert len(ids) == 4
    assert policy_id(copy.deepcopy(a)) == policy_id(a)  # the same policy: the same key
