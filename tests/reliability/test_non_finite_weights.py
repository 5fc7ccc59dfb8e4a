"""Weights holding NaN or inf (what a diverged training saves) are refused at load, naming the
file and the tensor, instead of failing later (a segfault in the attack's backward pass, the
renderer's ValueError on a NaN action)."""

from __future__ import annotations

import pytest
import torch

from advrl.io import ArtifactError


@pytest.mark.parametrize("part", ["vae", "mdrnn", "dynamics"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_a_world_model_part_with_non_finite_weights_is_refused(tmp_path, part, bad):
    from advrl.world_model.checkpoint import load_world_model, save_world_model
    from advrl.world_model.dynamics import CarDynamics
    from advrl.world_model.mdrnn import MDRNN
    from advrl.world_model.vae import VAE

    torch.manual_seed(0)
    parts = {"vae": VAE(latent=8, resolution=32, channels=(4, 8, 8, 8)), "mdrnn": MDRNN(latent=8, hidden=8, gaussians=2),
             "dynamics": CarDynamics(hidden=8, action_repeat=2)}
    name, tensor = next((n, t) for n, t in parts[part].state_dict().items() if t.is_floating_point())
    with torch.no_grad():
        tensor.fill_(bad)  # the whole tensor, as a diverged training leaves it
    save_world_model(tmp_path, parts["vae"], parts["mdrnn"], parts["dynamics"], frame_size=96, action_repeat=2)
    with pytest.raises(ArtifactError) as e:
        load_world_model(tmp_path)
    assert str(e.value) == (f"{tmp_path / f'{part}.pt'}: tensor {name!r} holds {tensor.numel()} non-finite value(s) "
                            f"(NaN or inf) of {tensor.numel()}: refused (a diverged training?); retrain or use "
                            f"another file")


def test_a_policy_with_non_finite_weights_is_refused(tmp_path):
    from advrl.policy.checkpoint import load_policy, save_policy_checkpoint
    from advrl.policy.networks import BetaActorCritic

    net = BetaActorCritic()
    with torch.no_grad():
        net.alpha_head[0].bias[0] = float("nan")
    path = tmp_path / "policy.pt"
    save_policy_checkpoint(path, net, {"action_repeat": 2, "frame_stack": 4})
    with pytest.raises(ArtifactError) as e:
        load_policy("a2c", path, "cpu", action_repeat=2, frame_stack=4)
    assert str(e.value) == (f"{path}: tensor 'alpha_head.0.bias' holds 1 non-finite value(s) (NaN or inf) of 3: "
                            f"refused (a diverged training?); retrain or use another file")
