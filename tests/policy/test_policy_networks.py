import torch

from advrl.policy.networks import BetaActorCritic, from_env_action, to_env_action

PPO_KEYS = {
    *(f"cnn_base.{i}.{p}" for i in (0, 2, 4, 6, 8, 10) for p in ("weight", "bias")),
    *(f"v.{i}.{p}" for i in (0, 2) for p in ("weight", "bias")),
    "fc.0.weight", "fc.0.bias", "alpha_head.0.weight", "alpha_head.0.bias", "beta_head.0.weight", "beta_head.0.bias",
}  # fmt: skip


def test_parameter_names_match_the_ppo_state_dict():
    assert set(BetaActorCritic().state_dict()) == PPO_KEYS


def test_shapes_and_ranges():
    torch.manual_seed(0)
    net = BetaActorCritic()
    obs = torch.rand(5, 4, 96, 96) * 2 - 1
    alpha, beta, value = net(obs)
    assert alpha.shape == beta.shape == (5, 3) and value.shape == (5,)
    assert (alpha >= 1).all() and (beta >= 1).all()
    assert net.features(obs).shape == (5, 256)
    a = net.act(obs, deterministic=False)  # a sample of pi(. | obs), in the env's action box
    assert a.shape == (5, 3) and (a[:, 0].abs() <= 1).all() and ((a[:, 1:] >= 0) & (a[:, 1:] <= 1)).all()


def test_deterministic_action_is_in_the_action_space_and_repeatable():
    net = BetaActorCritic().eval()
    obs = torch.rand(7, 4, 96, 96) * 2 - 1
    a = net.act(obs)
    assert a.shape == (7, 3)
    assert (a[:, 0].abs() <= 1).all() and ((a[:, 1:] >= 0) & (a[:, 1:] <= 1)).all()
    assert torch.equal(a, net.act(obs))
    one = net.act_np(obs[0].numpy())
    assert one.shape == (3,)
    torch.testing.assert_close(torch.from_numpy(one), a[0], rtol=1e-4, atol=1e-5)


def test_gradients_flow_through_act_to_the_observation():
    net = BetaActorCritic()
    obs = (torch.rand(2, 4, 96, 96) * 2 - 1).requires_grad_(True)
    net.act(obs, deterministic=True).pow(2).sum().backward()
    assert obs.grad is not None and obs.grad.abs().sum() > 0
    obs.grad = None
    net.act(obs, deterministic=False).sum().backward()  # rsample: reparameterised
    assert obs.grad.abs().sum() > 0


def test_action_mapping_round_trip():
    a01 = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.25, 0.75]])
    env = to_env_action(a01)
    torch.testing.assert_close(env, torch.tensor([[-1.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.25, 0.75]]))
    torch.testing.assert_close(from_env_action(env), a01)
