import json
import shutil

import numpy as np
import pytest
import torch

from advrl.io import ArtifactError, sha256_file
from advrl.world_model.data import (
    MANIFEST,
    ShardStream,
    WorldModelDataModule,
    load_shard,
    open_dataset,
)


def test_collect_writes_shards_and_manifest(tiny_data):
    root, m = tiny_data
    on_disk = json.loads((root / MANIFEST).read_text())
    assert on_disk["seeds"] == [5, 6, 7] and on_disk["frame_size"] == 96 and on_disk["action_repeat"] == 2
    assert on_disk["frames"] == sum(s["n"] for s in on_disk["shards"]) > 0
    assert on_disk["bytes_per_1000_frames"] > 0
    for s in on_disk["shards"]:
        assert sha256_file(root / s["file"]) == s["sha256"]
        assert 0.1 <= s["tau"] <= 0.4
        a = load_shard(root / s["file"])
        n = s["n"]
        assert a["frames"].shape == (n, 96, 96) and a["frames"].dtype == np.uint8
        assert a["actions"].shape == (n, 3) and a["actions"].dtype == np.float32
        assert a["states"].shape == (n, 8) and a["rewards"].shape == (n,) and a["dones"].shape == (n,)
        assert int(a["seed"]) == s["seed"]
        assert (a["actions"][:, 0] >= -1).all() and (a["actions"][:, 1:] >= 0).all() and (a["actions"] <= 1).all()
        # the noise moved the actions off the policy's own
        assert np.abs(a["actions"] - a["policy_actions"]).max() > 0.01
        # consecutive car states follow each other in time (one decision = 2 physics frames)
        assert np.allclose(np.diff(a["states"][:, 7]), 2 / 50, atol=1e-4)


def test_datamodule_streams_shapes(tiny_data):
    root, m = tiny_data
    dm = WorldModelDataModule(root, frame_size=96, action_repeat=2, mode="frames", batch_size=5, val_fraction=0.34)
    assert {s.seed for s in dm.val_shards} == {7} and {s.seed for s in dm.train_shards} == {5, 6}
    b = next(iter(dm.train_dataloader()))
    assert b["frame"].shape == (5, 96, 96) and b["frame"].dtype == torch.uint8
    n_train = sum(s.n for s in dm.train_shards)
    assert sum(len(x["frame"]) for x in dm.train_dataloader()) == n_train
    dm = WorldModelDataModule(root, frame_size=96, mode="sequences", batch_size=4, seq_len=6, seq_stride=3,
                              val_seeds=[5])
    b = next(iter(dm.train_dataloader()))
    assert b["frames"].shape == (4, 7, 96, 96) and b["actions"].shape == (4, 6, 3) and b["states"].shape == (4, 7, 8)
    # windows are contiguous: the times inside each window step by one decision
    assert torch.allclose(b["states"][:, 1:, 7] - b["states"][:, :-1, 7], torch.tensor(0.04), atol=1e-4)
    v = next(iter(dm.val_dataloader()))
    assert v["frames"].shape[1:] == (7, 96, 96)


def test_shard_cache_streams_every_frame_once(tiny_data):
    root, _ = tiny_data
    idx = open_dataset(root)
    ds = ShardStream(idx.shards, "frames", cache=1, shuffle=True, seed=3)
    assert len(list(ds)) == sum(s.n for s in idx.shards)


def _one_line(e):
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_empty_and_missing_dir(tmp_path):
    with pytest.raises(ArtifactError) as e:
        open_dataset(tmp_path)
    assert str(tmp_path) in _one_line(e) and "empty" in str(e.value)
    with pytest.raises(ArtifactError) as e:
        WorldModelDataModule(tmp_path / "nope")
    assert "not found" in _one_line(e)


def test_truncated_shard(tiny_data, tmp_path):
    root, m = tiny_data
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    shard = bad / m["shards"][1]["file"]
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError) as e:
        WorldModelDataModule(bad, frame_size=96)
    msg = _one_line(e)
    assert str(shard) in msg and "truncated" in msg


def test_modified_shard_fails_sha(tiny_data, tmp_path):
    root, m = tiny_data
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    entry = m["shards"][0]
    a = load_shard(bad / entry["file"])
    a["rewards"] = a["rewards"] + 1
    np.savez_compressed(bad / entry["file"], **a)
    with pytest.raises(ArtifactError) as e:
        open_dataset(bad)
    assert entry["file"] in _one_line(e) and "sha256" in str(e.value)


def test_frame_size_mismatch(tiny_data, tmp_path):
    root, m = tiny_data
    with pytest.raises(ArtifactError) as e:
        WorldModelDataModule(root, frame_size=64)
    msg = _one_line(e)
    assert str(root / MANIFEST) in msg and "96x96" in msg and "frame_size=64" in msg
    # a shard whose frames disagree with its manifest is named too
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    entry = m["shards"][0]
    a = load_shard(bad / entry["file"])
    a["frames"] = a["frames"][:, :64, :64].copy()
    np.savez_compressed(bad / entry["file"], **a)
    with pytest.raises(ArtifactError) as e:
        open_dataset(bad, frame_size=96)
    assert entry["file"] in _one_line(e) and "64x64" in str(e.value)
    with pytest.raises(ArtifactError) as e:
        open_dataset(root, action_repeat=8)
    assert "action_repeat=2" in _one_line(e)


@pytest.mark.slow
def test_collect_with_two_workers_matches_one(tiny_data, tmp_path):
    """Two worker processes (spawned, one env each) write the same shards as one process."""
    from advrl.world_model.data import collect

    from .conftest import tiny_cfg

    root, m1 = tiny_data
    m2 = collect(tiny_cfg(collect={"workers": 2}), tmp_path / "two", progress=False)
    assert m2["renderer"] == m1["renderer"]
    assert [s["sha256"] for s in m2["shards"]] == [s["sha256"] for s in m1["shards"]]


def test_collect_with_our_agent_drives_as_the_shipped_a2c_given_as_an_actor(tmp_path):
    """`world_model.collect.policy=a2c` loads the shipped agent (advrl/assets/policy_a2c.pt) in the
    worker: the same shards as handing collect() that network itself."""
    from advrl.policy.checkpoint import load_policy
    from advrl.policy.config import ASSET_CHECKPOINT
    from advrl.world_model.data import collect

    from .conftest import tiny_cfg

    cfg = tiny_cfg(collect={"rollouts": 1, "decisions": 8, "burn_in": 2, "policy": "a2c"})
    by_name = collect(cfg, tmp_path / "by_name", progress=False)
    given = collect(cfg, tmp_path / "given", actor=load_policy("a2c", ASSET_CHECKPOINT), progress=False)
    assert by_name["policy"] == "a2c" and given["policy"] == "custom"
    assert [s["sha256"] for s in by_name["shards"]] == [s["sha256"] for s in given["shards"]]
    a = load_shard(tmp_path / "by_name" / by_name["shards"][0]["file"])
    assert np.abs(np.diff(a["policy_actions"], axis=0)).max() > 0  # a policy that looks, not a constant


def test_collect_refuses_a_bad_a2c_checkpoint_in_one_line_writing_nothing(tmp_path):
    from advrl.policy.checkpoint import CheckpointError
    from advrl.world_model.data import collect

    from .conftest import tiny_cfg

    # the shipped agent was trained at action repeat 2
    with pytest.raises(CheckpointError) as e:
        collect(tiny_cfg(action_repeat=4, collect={"rollouts": 1, "policy": "a2c"}), tmp_path / "r4", progress=False)
    assert "trained with action_repeat=2, but this run has world_model.action_repeat=4" in _one_line(e)
    assert not (tmp_path / "r4").exists()
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError) as e:
        collect(tiny_cfg(collect={"rollouts": 1, "policy": "a2c", "policy_path": str(missing)}), tmp_path / "m",
                progress=False)
    assert f"policy checkpoint {missing} is missing" in _one_line(e)
    assert not (tmp_path / "m").exists()
