import math

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from advrl.world_model.data import load_shard, open_dataset
from advrl.world_model.dynamics import CarDynamics, DynamicsModule
from advrl.world_model.mdrnn import MDRNN, MDRNNModule, gmm_nll
from advrl.world_model.predictor import WorldModel
from advrl.world_model.vae import VAE, VAEModule, to_resolution


def _frames(tiny_data, n=16):
    root, _ = tiny_data
    idx = open_dataset(root)
    return torch.from_numpy(load_shard(idx.shards[0].path, ("frames",))["frames"][:n])


def _train(module, batch, steps, lr=3e-3):
    opt = torch.optim.Adam(module.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        loss = module.training_step(batch, 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def _quiet(module):
    module.log = lambda *a, **k: None
    module.log_dict = lambda *a, **k: None
    return module


def test_vae_trains(tiny_data):
    torch.manual_seed(0)
    frames = _frames(tiny_data)
    m = _quiet(VAEModule(VAE(8, 32, (4, 8, 8, 16)), lr=3e-3))
    losses = _train(m, {"frame": frames}, 15)
    assert all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-3:]) < losses[0]
    recon, mu, logvar = m.vae(frames)
    assert recon.shape == (16, 32, 32) and mu.shape == (16, 8)
    assert recon.min() >= -1.0 and recon.max() <= 1.0


def test_to_resolution_uses_newest_frame():
    x = torch.zeros(2, 4, 96, 96)
    x[:, -1] = 0.5
    y = to_resolution(x, 64)
    assert y.shape == (2, 1, 64, 64) and torch.allclose(y, torch.tensor(0.5))
    u8 = torch.full((2, 96, 96), 128, dtype=torch.uint8)
    assert torch.allclose(to_resolution(u8, 32), torch.tensor(0.0))


@pytest.mark.parametrize("mixture, rollout", [("per_dim", 0), ("shared", 0), ("per_dim", 4)])
def test_mdrnn_trains(mixture, rollout):
    torch.manual_seed(0)
    B, T, D = 8, 10, 6
    a = torch.rand(B, T, 3) * 2 - 1
    z = torch.zeros(B, T + 1, D)
    for t in range(T):  # a latent that moves with the action
        z[:, t + 1] = 0.9 * z[:, t] + 0.3 * a[:, t, :1] + 0.01 * torch.randn(B, D)
    m = _quiet(MDRNNModule(MDRNN(D, 3, 32, 3, mixture), lr=3e-3, rollout_horizon=rollout, rollout_weight=10.0))
    losses = _train(m, {"mu": z, "logvar": torch.zeros_like(z), "actions": a}, 30)
    assert all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-3:]) < losses[0] - 0.1


def test_gmm_nll_matches_torch_distributions():
    torch.manual_seed(1)
    K, D = 3, 4
    x = torch.randn(5, D)
    mu, log_sigma = torch.randn(5, K, D), 0.3 * torch.randn(5, K, D)
    logit = torch.randn(5, K, D)
    ours = gmm_nll(x, logit, mu, log_sigma)
    ref = torch.zeros(5)
    for d in range(D):  # per dimension: a product of 1-D mixtures
        mix = MixtureSameFamily(Categorical(logits=logit[:, :, d]), Normal(mu[:, :, d], log_sigma[:, :, d].exp()))
        ref -= mix.log_prob(x[:, d])
    assert torch.allclose(ours, ref, atol=1e-5)
    logit_s = torch.randn(5, K)
    ours = gmm_nll(x, logit_s, mu, log_sigma, shared=True)
    ref = -MixtureSameFamily(Categorical(logits=logit_s), Independent(Normal(mu, log_sigma.exp()), 1)).log_prob(x)
    assert torch.allclose(ours, ref, atol=1e-5)


@pytest.mark.parametrize("shared", [False, True])
def test_gmm_nll_finite_for_extremes(shared):
    K, D = 5, 3
    x = torch.tensor([[0.0, 1e3, -1e3]])
    mu = torch.zeros(1, K, D, requires_grad=True)
    for ls in (-100.0, -30.0, 30.0, 100.0):
        log_sigma = torch.full((1, K, D), ls, requires_grad=True)
        logit = torch.full((1, K) if shared else (1, K, D), 50.0, requires_grad=True)
        nll = gmm_nll(x, logit, mu, log_sigma, shared=shared)
        nll.sum().backward()
        assert torch.isfinite(nll).all(), (ls, nll)
        assert torch.isfinite(mu.grad).all() and torch.isfinite(logit.grad).all()
    # and the network's own sigmas stay within its soft bounds
    net = MDRNN(3, 3, 8, K, log_sigma_min=-6.0, log_sigma_max=2.0)
    p = net.step(torch.full((1, 3), 1e4), torch.zeros(1, 3))
    assert p["log_sigma"].min() >= -6.0 and p["log_sigma"].max() <= 2.0


def test_dynamics_trains(tiny_data):
    torch.manual_seed(0)
    root, _ = tiny_data
    idx = open_dataset(root)
    a = load_shard(idx.shards[0].path, ("states", "actions"))
    s = torch.from_numpy(a["states"]).double()
    act = torch.from_numpy(a["actions"]).double()
    H = 4
    states = torch.stack([s[i:i + H + 1] for i in range(len(s) - H)])
    actions = torch.stack([act[i:i + H] for i in range(len(s) - H)])
    g = CarDynamics(32, 2, 2)
    g.fit_normalisation(s[:-1], act[:-1], s[1:])
    m = _quiet(DynamicsModule(g, lr=3e-3))
    losses = _train(m, {"states": states, "actions": actions}, 25)
    assert all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-3:]) < losses[0]
    nxt = g.step(s[:3], act[:3])
    assert nxt.shape == (3, 8)
    assert torch.allclose(nxt[:, 7], s[:3, 7] + 0.04)


def _world_model(latent=8, res=32):
    torch.manual_seed(0)
    g = CarDynamics(16, 2, 2)
    torch.nn.init.normal_(g.net[-1].weight, std=0.1)  # a fresh g starts as the zero-delta prior
    return WorldModel(VAE(latent, res, (4, 8, 8, 16)), MDRNN(latent, 3, 16, 3), g)


def test_predictor_gradients_reach_the_action():
    wm = _world_model()
    B = 3
    frames = torch.rand(B, 4, 96, 96) * 2 - 1
    state = torch.tensor([[10.0, 5.0, 0.3, -3.0, 20.0, 0.1, 0.0, 2.0]]).repeat(B, 1)
    action = torch.tensor([[0.2, 0.5, 0.0]]).repeat(B, 1).requires_grad_(True)
    h = wm.initial_state(B)
    frame, z, h1, s1 = wm.step(frames, h, action, state)
    assert frame.shape == (B, 32, 32) and z.shape == (B, 8) and h1[0].shape == (B, 16) and s1.shape == (B, 8)
    target = wm.to_model(torch.zeros(B, 96, 96))
    ((frame - target) ** 2).mean().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0
    action.grad = None
    s1[:, :2].sum().backward()  # g: position depends on the action
    assert action.grad.abs().sum() > 0
    # a latent input works too, and each batch row only depends on its own action
    act = torch.zeros(B, 3, requires_grad=True)
    f2, *_ = wm.step(z.detach(), None, act)
    f2[0].sum().backward()
    assert act.grad[0].abs().sum() > 0 and act.grad[1:].abs().sum() == 0


def test_imagine_batched_and_differentiable():
    wm = _world_model()
    B, T = 2, 5
    actions = torch.zeros(B, T, 3, requires_grad=True)
    start = torch.rand(B, 96, 96) * 2 - 1
    state = torch.zeros(B, 8)
    state[:, 4] = 10.0
    frames, states = wm.imagine(start, state, actions)
    assert frames.shape == (B, T, 32, 32) and states.shape == (B, T, 8)
    (frames[:, -1].mean() + states[:, -1, 0].sum()).backward()
    assert actions.grad[:, 0].abs().sum() > 0  # the first action influences the last prediction
    # imagine == repeated step with fed-back latents
    with torch.no_grad():
        z, h = wm.encode(start), None
        for t in range(T):
            f, z, h, _ = wm.step(z, h, actions[:, t])
        assert torch.allclose(f, frames[:, -1], atol=1e-5)


def test_a_world_model_serves_a_multiple_of_its_action_repeat_composed():
    from advrl.world_model.dynamics import CarDynamics
    from advrl.world_model.mdrnn import MDRNN
    from advrl.world_model.predictor import RepeatedDynamics, WorldModel
    from advrl.world_model.vae import VAE

    torch.manual_seed(0)
    dyn = CarDynamics(hidden=16, action_repeat=2)
    for prm in dyn.net.parameters():
        torch.nn.init.normal_(prm, std=0.1)
    wm = WorldModel(VAE(latent=8, resolution=64, channels=(4, 8, 8, 8)), MDRNN(latent=8, hidden=16, gaussians=2), dyn)
    w4 = wm.with_repeat(4)
    assert isinstance(w4.dynamics, RepeatedDynamics) and w4.dynamics.action_repeat == 8 and w4.vae is wm.vae
    s = torch.tensor([[1.0, 2.0, 0.3, 5.0, 20.0, 0.1, 0.05, 3.0]])
    a = torch.tensor([[0.2, 0.5, 0.0]])
    ref = s
    for _ in range(4):
        ref = dyn.step(ref, a)
    torch.testing.assert_close(w4.dynamics.step(s, a), ref)
    assert float(w4.dynamics.step(s, a).detach()[0, 7] - s[0, 7]) == pytest.approx(8 / 50)
    # latents: four of the model's decisions per env decision, its own latent fed back in between
    z = torch.randn(1, 8)
    z_ref, h = z, None
    for _ in range(4):
        z_ref, h = wm.step_latent(z_ref, h, a)
    z4, h4 = w4.step_latent(z, None, a)
    torch.testing.assert_close(z4, z_ref)
    # teacher forcing over a window: at repeat 1 the sequence call, composed the same loop
    zs, acts = torch.randn(5, 8), torch.rand(5, 3)
    seq = wm.teacher_forced_latents(zs, acts)
    loop, hidden = [], None
    for t in range(5):
        nxt, hidden = wm.step_latent(zs[t:t + 1], hidden, acts[t:t + 1])
        loop.append(nxt)
    torch.testing.assert_close(seq, torch.cat(loop), rtol=1e-5, atol=1e-5)
    assert w4.teacher_forced_latents(zs, acts).shape == (5, 8)


def test_teacher_forced_frames_is_the_direct_mdrnn_sequence_call():
    """The closed loop's prediction: the real frames encoded, the MD-RNN over the window in one
    call from a zero state, the mixture means decoded (what the attack called on the networks)."""
    wm = _world_model()
    torch.manual_seed(1)
    frames = torch.rand(6, 96, 96) * 2 - 1
    actions = (torch.rand(6, 3) * 2 - 1).requires_grad_(True)
    out = wm.teacher_forced_frames(frames, actions)
    with torch.no_grad():
        z = wm.vae.encode(frames)[0]
    ref = wm.vae.decode(wm.mdrnn.predict_mean(wm.mdrnn(z[None], actions[None], None), wm.mode)[0])
    assert out.shape == (6, 32, 32)
    assert torch.equal(out, ref)
    # and the same as feeding the real latent at every step (teacher forcing), one decision at a time
    hidden, loop = None, []
    for t in range(6):
        f, _, hidden, _ = wm.step(frames[t:t + 1], hidden, actions[t:t + 1])
        loop.append(f)
    torch.testing.assert_close(out, torch.cat(loop), rtol=1e-5, atol=1e-5)
    (g,) = torch.autograd.grad(out.sum(), actions)
    assert g.abs().sum() > 0
