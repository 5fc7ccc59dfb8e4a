import json

import numpy as np
import pytest
import torch

from advrl.policy.checkpoint import CheckpointError, load_policy, manifest_path, save_policy_checkpoint
from advrl.policy.networks import BetaActorCritic


class NotATensor:
    def __init__(self):
        self.payload = "anything"


@pytest.fixture
def saved(tmp_path):
    net = BetaActorCritic()
    path = tmp_path / "policy.pt"
    manifest = save_policy_checkpoint(
        path, net, {"action_repeat": 2, "frame_stack": 4}, config={"x": 1}, command="cmd"
    )
    return path, net, manifest


def test_round_trip_with_manifest(saved):
    path, net, manifest = saved
    assert manifest_path(path).exists()
    on_disk = json.loads(manifest_path(path).read_text())
    assert on_disk["sha256"] == manifest["sha256"] and len(manifest["sha256"]) == 64
    assert on_disk["meta"]["arch"] == "paper_beta_cnn" and on_disk["command"] == "cmd"
    assert "git_commit" in on_disk and on_disk["config"] == {"x": 1}
    loaded = load_policy("a2c", path, "cpu", action_repeat=2, frame_stack=4)
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    assert not loaded.training and loaded.meta["action_repeat"] == 2
    assert not list(path.parent.glob("*.tmp"))  # atomic write left nothing behind


def test_paper_ppo_loads_and_drives(paper_ppo_path):
    from advrl.envs.wrappers import make_agent_env

    net = load_policy("paper_ppo", paper_ppo_path, "cpu", action_repeat=8, frame_stack=4)
    assert net.meta["action_repeat"] == 8
    env = make_agent_env(8, "gymnasium")
    obs, _ = env.reset(seed=7001)
    total = 0.0
    for _ in range(25):  # 200 frames
        obs, r, term, trunc, _ = env.step(net.act_np(obs))
        total += r
        assert not (term or trunc)
    env.close()
    assert total > 60  # it drives along the road, collecting tiles (random play stays below 0)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match=r"nope\.pt is missing; expected the a2c checkpoint"):
        load_policy("a2c", tmp_path / "nope.pt")


def test_a_missing_paper_ppo_says_where_to_give_it(tmp_path, monkeypatch):
    from advrl.policy.config import PolicyConfig

    monkeypatch.setenv("ADVRL_PAPER_PPO", str(tmp_path / "elsewhere.pkl"))
    path = PolicyConfig(name="paper_ppo").checkpoint_path()
    assert path == tmp_path / "elsewhere.pkl"  # the environment variable, not a fixed path
    with pytest.raises(CheckpointError) as err:
        load_policy("paper_ppo", path)
    assert "policy.checkpoint=<file>" in str(err.value) and "ADVRL_PAPER_PPO=<file>" in str(err.value)


def test_unknown_name(tmp_path):
    with pytest.raises(CheckpointError, match=r"unknown policy 'ppo2'; allowed: a2c, paper_ppo"):
        load_policy("ppo2", tmp_path / "x.pt")


def test_truncated_file(saved, tmp_path):
    path, _, _ = saved
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=r"truncated\.pt is truncated or not a torch checkpoint"):
        load_policy("a2c", bad)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_policy("a2c", junk)


def test_sha256_mismatch_is_refused(saved):
    path, _, _ = saved
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_policy("a2c", path)


def test_wrong_architecture(tmp_path):
    sd = BetaActorCritic().state_dict()
    sd.pop("fc.0.weight")
    sd["extra.weight"] = torch.zeros(3)
    sd["v.2.weight"] = torch.zeros(2, 100)
    path = tmp_path / "arch.pt"
    torch.save(sd, path)
    with pytest.raises(CheckpointError) as e:
        load_policy("paper_ppo", path)
    msg = str(e.value)
    assert "arch.pt does not fit" in msg and "missing 1 keys (e.g. fc.0.weight)" in msg
    assert "unexpected 1 keys (e.g. extra.weight)" in msg and "v.2.weight (2, 100) != (1, 100)" in msg
    assert "\n" not in msg


def test_pickled_object_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save(
        {"state_dict": BetaActorCritic().state_dict(), "meta": {"action_repeat": 2}, "x": NotATensor()}, path
    )
    with pytest.raises(CheckpointError, match=r"evil\.pt holds pickled objects other than tensors, refused"):
        load_policy("a2c", path)


def test_env_mismatch_is_refused(saved):
    path, _, _ = saved
    with pytest.raises(
        CheckpointError, match="trained with action_repeat=2, but the env uses action_repeat=8"
    ):
        load_policy("a2c", path, action_repeat=8)
    with pytest.raises(CheckpointError, match="frame_stack=4, but the env uses frame_stack=2"):
        load_policy("a2c", path, frame_stack=2)


def test_lightning_checkpoint_is_accepted(tmp_path):
    from advrl.policy.bc import BehaviourCloning

    module = BehaviourCloning()
    path = tmp_path / "bc.ckpt"
    torch.save({"state_dict": module.state_dict(), "pytorch-lightning_version": "2.x"}, path)
    net = load_policy("a2c", path)
    x = torch.zeros(1, 4, 96, 96)
    np.testing.assert_allclose(net.act(x).detach().numpy(), module.net.act(x).detach().numpy(), rtol=1e-6)


def test_shipped_policy_loads_and_matches_its_manifest():
    from advrl.policy.config import ASSET_CHECKPOINT

    if not ASSET_CHECKPOINT.is_file():
        pytest.skip("advrl/assets/policy_a2c.pt is not there")
    net = load_policy("a2c", ASSET_CHECKPOINT, action_repeat=2, frame_stack=4)  # verifies the sha256
    manifest = json.loads(manifest_path(ASSET_CHECKPOINT).read_text())
    assert manifest["file"] == ASSET_CHECKPOINT.name and manifest["command"].startswith("python -m advrl.run")
    assert len(manifest["evaluation"]["returns"]) == 20 and manifest["evaluation"]["mean"] >= 800
    assert ASSET_CHECKPOINT.stat().st_size <= 10 * 2**20
    assert net.meta["action_repeat"] == 2
