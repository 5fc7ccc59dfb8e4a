import json

import pytest
import torch

from advrl.io import ArtifactError, sha256_file
from advrl.world_model.checkpoint import load_world_model, save_world_model
from advrl.world_model.dynamics import CarDynamics
from advrl.world_model.mdrnn import MDRNN
from advrl.world_model.vae import VAE


class NotAStateDict:
    def __init__(self):
        self.x = 1


@pytest.fixture
def ckpt(tmp_path):
    torch.manual_seed(0)
    vae, mdrnn, dyn = VAE(8, 32, (4, 8, 8, 16)), MDRNN(8, 3, 16, 3), CarDynamics(16, 2, 2)
    dyn.in_std.fill_(2.0)  # a buffer that must survive the round trip
    path = save_world_model(tmp_path / "wm", vae, mdrnn, dyn, frame_size=96, action_repeat=2, renderer="fast",
                            config={"x": 1}, validation={"vae_mse": 0.01}, command="pytest")
    return path.parent, (vae, mdrnn, dyn)


def test_round_trip(ckpt):
    root, (vae, mdrnn, dyn) = ckpt
    wm, m = load_world_model(root, frame_size=96, latent=8, action_repeat=2)
    assert m["validation"] == {"vae_mse": 0.01} and m["command"] == "pytest" and "git" in m
    for name in ("vae", "mdrnn", "dynamics"):
        assert sha256_file(root / m["files"][name]["file"]) == m["files"][name]["sha256"]
    x = torch.rand(2, 96, 96)
    a = torch.rand(2, 3)
    s = torch.rand(2, 8)
    with torch.no_grad():
        f1, z1, _, s1 = wm.step(x, None, a, s)
        z0 = vae.encode(x)[0]
        p = mdrnn.step(z0, a, mdrnn.initial_state(2))
        f0 = vae.decode(mdrnn.predict_mean(p))
        assert torch.allclose(f1, f0) and torch.allclose(s1, dyn.step(s, a))
    assert torch.equal(wm.dynamics.in_std, dyn.in_std)


@pytest.mark.parametrize("kw, text", [
    ({"frame_size": 64}, "frame_size=96 but this run has world_model.frame_size=64"),
    ({"latent": 32}, "latent=8 but this run has world_model.latent=32"),
    ({"action_repeat": 8}, "action_repeat=2 but this run has world_model.action_repeat=8"),
])
def test_refuses_mismatch(ckpt, kw, text):
    root, _ = ckpt
    with pytest.raises(ArtifactError) as e:
        load_world_model(root, **kw)
    msg = str(e.value)
    assert text in msg and str(root / "manifest.json") in msg and "\n" not in msg


def test_refuses_pickled_object(ckpt):
    root, _ = ckpt
    torch.save({"obj": NotAStateDict()}, root / "mdrnn.pt")
    m = json.loads((root / "manifest.json").read_text())
    m["files"]["mdrnn"]["sha256"] = sha256_file(root / "mdrnn.pt")  # even with a matching hash
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError) as e:
        load_world_model(root)
    assert str(root / "mdrnn.pt") in str(e.value) and "refused" in str(e.value)


def test_refuses_modified_file(ckpt):
    root, _ = ckpt
    sd = torch.load(root / "vae.pt", weights_only=True)
    sd["fc_mu.bias"] += 1
    torch.save(sd, root / "vae.pt")
    with pytest.raises(ArtifactError) as e:
        load_world_model(root)
    assert "vae.pt" in str(e.value) and "sha256" in str(e.value)


def test_missing_checkpoint(tmp_path):
    with pytest.raises(ArtifactError) as e:
        load_world_model(tmp_path / "none")
    assert "not found" in str(e.value)
