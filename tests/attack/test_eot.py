"""attack.eot: the conditions (seeded, within their ranges), the batched pass over K conditions
against K single-condition passes (same loss and gradient), the validation judge and the
held-out evaluation, and the bad input refused before any optimisation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import advrl.attack.eot as E
import advrl.envs.conditions as C
from advrl.attack.closed_loop import closed_loop_loss, g_chain, g_transfer
from advrl.attack.optimise import AttackProblem
from advrl.config.schema import ConfigError, EnvConfig, EotConfig
from advrl.envs.window import EpisodeWindow
from advrl.geometry.gray import GRAY_HI, GRAY_LO, GRAY_SCALE
from tests.attack.test_optimise import make_problem, problem_parts  # noqa: F401  (the fixture)
from tests.test_attack_cli import tiny_world  # noqa: F401  (fixture)

EOT = EotConfig(samples=4, along=0.5, across=0.25, rotation=5.0, start_shift=2, start_noise=0.1, gain=0.03,
                offset=3.0)


def draws(seed, n=200):
    rng = np.random.default_rng(seed)
    s = C.ConditionSampler(EOT)
    return [s.condition(rng, s.start(rng)) for _ in range(n)]


def test_the_sampler_is_seeded_and_stays_within_its_ranges():
    a, b, c = draws(1), draws(1), draws(2)
    assert a == b, "the same seed draws the same conditions"
    assert a != c
    arr = np.array([[d.along, d.across, d.rotation, d.gain, d.offset, d.start.shift] for d in a])
    lim = np.array([EOT.along, EOT.across, EOT.rotation, EOT.gain, EOT.offset, EOT.start_shift])
    centre = np.array([0, 0, 0, 1, 0, 0])
    assert (np.abs(arr - centre) <= lim + 1e-12).all()
    # the whole range is used, not a corner of it
    assert (np.abs(arr - centre).max(axis=0) > 0.8 * lim).all()
    assert set(arr[:, 5].astype(int)) == set(range(-EOT.start_shift, EOT.start_shift + 1))
    assert len({d.start.noise_seed for d in a}) == len(a)


def test_moved_phi_is_a_rigid_motion_along_its_own_edges():
    phi = np.array([[10.0, 20.0], [10.0, 12.0], [28.0, 12.0], [28.0, 20.0]])[[3, 2, 1, 0]]  # corner 3 -> 0 along x
    along, across = C.phi_axes(phi)
    moved = C.moved_phi(phi, along=0.5, across=-0.25)
    assert np.allclose(moved - phi, 0.5 * along - 0.25 * across)
    turned = C.moved_phi(phi, rotation=5.0)
    sides = lambda q: np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1)  # noqa: E731
    assert np.allclose(sides(turned), sides(phi)) and np.allclose(turned.mean(0), phi.mean(0))
    d0, d1 = phi[0] - phi[3], turned[0] - turned[3]
    angle = np.degrees(np.arctan2(d0[0] * d1[1] - d0[1] * d1[0], d0 @ d1))
    assert angle == pytest.approx(5.0)


def test_appearance_scales_the_luminance_and_offsets_gray_levels():
    patch = torch.linspace(-0.9, 0.9, 12).reshape(1, 1, 3, 4)
    assert C.appearance(patch) is patch
    lit = C.appearance(patch, gain=1.03, offset=3.0)
    assert torch.allclose(lit, (patch + 1) * 1.03 - 1 + 3 / GRAY_SCALE)
    assert C.appearance(torch.full((1, 1, 2, 2), 0.99), 1.1, 3.0).max() <= GRAY_HI
    assert C.appearance(torch.full((1, 1, 2, 2), -1.0), 0.9, -3.0).min() >= GRAY_LO


def test_a_start_variant_moves_the_start_and_perturbs_the_actions_before_it():
    scn = type("S", (), {"start": 20, "start_actions": np.tile([[0.0, 0.5, 0.0]], (20, 1)),
                         "benign_actions": np.tile([[0.1, 0.4, 0.0]], (5, 1))})()
    assert np.array_equal(C.StartVariant().start_actions(scn, 0.1, 10), scn.start_actions)
    later = C.StartVariant(2, None).start_actions(scn, 0.1, 10)
    assert len(later) == 22 and np.allclose(later[20:], [[0.1, 0.4, 0.0]] * 2)
    noisy = C.StartVariant(-1, 7).start_actions(scn, 0.1, 10)
    assert len(noisy) == 19 and np.array_equal(noisy, C.StartVariant(-1, 7).start_actions(scn, 0.1, 10))
    changed = np.flatnonzero((noisy != scn.start_actions[:19]).any(axis=1))
    assert changed.min() == 19 - 10 and (noisy[:, 2] == 0).all(), "steering and gas only, last decisions"
    assert noisy[:, 0].min() >= -1 and noisy[:, 1:].min() >= 0 and noisy[:, 1:].max() <= 1


def _builtins(parts, T):
    """Three conditions on the synthetic problem: other starts, Phi moved, other gains."""
    policy, world, window, phi, target = parts
    base = make_problem(parts, T=T, objective="state")
    out = []
    for n, (along, across, rot, gain, off) in zip((30, 31, 29), [(0, 0, 0, 1, 0), (0.4, -0.3, 4.0, 1.03, 2.0),
                                                               (-0.5, 0.2, -3.0, 0.97, -3.0)], strict=True):
        w = EpisodeWindow(2, np.tile(np.array([[0.0, 0.6, 0.0]], np.float32), (n, 1)),
                          EnvConfig(action_repeat=2, renderer="fast"))
        cs = w.car_state()
        path = np.array([[cs.x - t, cs.y + 2.0 * t, cs.heading] for t in range(T + 1)])
        start = E.BuiltStart(C.StartVariant(n - 30, None), w, path, path[-1], path[-1])
        out.append((C.Condition(start.variant, along, across, rot, gain, off), start))
    return base, out


def test_the_batched_pass_is_the_mean_of_single_condition_passes(problem_parts):  # noqa: F811
    T = 4
    base, conds = _builtins(problem_parts, T)
    phi0 = base.phi.double().numpy()
    try:
        patch = (torch.rand(1, 1, 25, 30, generator=torch.Generator().manual_seed(3)) - 0.5).requires_grad_(True)
        runs = [E.condition_run(c, s, phi0, (25, 30), "cpu") for c, s in conds]
        loss, rec = closed_loop_loss(base, patch, runs)
        (grad,) = torch.autograd.grad(loss, patch)
        singles, grads = [], []
        for c, s in conds:
            x = patch.detach().clone().requires_grad_(True)
            p = AttackProblem(policy=base.policy, world=base.world, window=s.window,
                              phi=torch.as_tensor(c.phi(phi0), dtype=torch.float32), target_frame=base.target_frame,
                              T=T, eps=base.eps, action_repeat=2, objective="state",
                              target_path=torch.as_tensor(s.trajectory, dtype=torch.float32))
            single, r = p.loss(c.appear(x), 0)
            singles.append(single)
            grads.append(torch.autograd.grad(single, x)[0])
            if c == conds[0][0]:
                assert np.allclose(r.actions, rec.actions, atol=1e-5), "the record holds condition 0's actions"
        assert float(loss.detach()) == pytest.approx(float(torch.stack(singles).detach().mean()), rel=1e-4)
        want = torch.stack(grads).mean(0)
        assert want.abs().max() > 0, "the gradient reaches the patch"
        assert torch.allclose(grad, want, rtol=1e-3, atol=1e-4 * float(want.abs().max()))
    finally:
        for _, s in conds:
            s.close()


def test_an_iterations_conditions_start_from_different_starts(problem_parts, monkeypatch):  # noqa: F811
    """A start is one simulator: two conditions at one start would step it twice per decision."""
    monkeypatch.setattr(E, "allowed_placement", lambda start, phi: True)  # the synthetic Phi is near the road
    base, conds = _builtins(problem_parts, 3)
    try:
        starts = [s for _, s in conds]
        p = E.EotProblem(base, starts, C.ConditionSampler(EotConfig(along=0.1, across=0.1, rotation=1.0)), 3, 0,
                         base.phi.double().numpy())
        for it in range(5):
            runs = p.conditions(it, (25, 30))
            assert sorted(id(r.start) for r in runs) == sorted(id(s) for s in starts)
            assert [r.condition for r in runs] == [r.condition for r in p.conditions(it, (25, 30))], "seeded by it"
        assert p.conditions(0, (25, 30))[0].condition != p.conditions(1, (25, 30))[0].condition
        p.samples = 4
        with pytest.raises(ValueError, match="4 conditions need as many starts; the pool has 3"):
            p.conditions(0, (25, 30))
    finally:
        for _, s in conds:
            s.close()
    with pytest.raises(ConfigError, match=r"^attack\.eot\.starts=4 is below attack\.eot\.samples=8: allowed >= "):
        EotConfig(samples=8, starts=4)


def test_with_eot_nominal_every_iteration_holds_the_nominal_condition_first(problem_parts, monkeypatch):  # noqa: F811
    """attack.eot.nominal: the first condition of every iteration is the nominal one at the pool's
    nominal start (index 0), the others drawn from the rest of the pool; off, the draws stay as
    they were (the same stream)."""
    monkeypatch.setattr(E, "allowed_placement", lambda start, phi: True)  # the synthetic Phi is near the road
    base, conds = _builtins(problem_parts, 3)
    try:
        starts = [s for _, s in conds]
        sampler = C.ConditionSampler(EotConfig(along=0.1, across=0.1, rotation=1.0))
        phi0 = base.phi.double().numpy()
        anchored = E.EotProblem(base, starts, C.ConditionSampler(EotConfig(samples=2, along=0.1, across=0.1, rotation=1.0,
                                                                           nominal=True)), 2, 0, phi0)
        plain = E.EotProblem(base, starts, sampler, 2, 0, phi0)
        firsts = set()
        for it in range(8):
            runs = anchored.conditions(it, (25, 30))
            assert runs[0].condition == C.NOMINAL and runs[0].start is starts[0]
            rest = [r.start for r in runs[1:]]
            assert len(rest) == 1 and rest[0] is not starts[0]
            assert all(r.condition != C.NOMINAL for r in runs[1:])
            firsts.add(plain.conditions(it, (25, 30))[0].start is starts[0])
            assert [r.condition for r in runs] == [r.condition for r in anchored.conditions(it, (25, 30))], "seeded by it"
        assert firsts == {True, False}, "off, the nominal start is one of the pool's draws"
        rng = np.random.default_rng([0, E.ITERATION, 3])
        want = [(int(i), E.draw_allowed(sampler, rng, starts[int(i)], phi0)) for i in rng.choice(3, size=2, replace=False)]
        assert E.iteration_draws(sampler, starts, 2, 0, 3, phi0) == want, "off: the stream the results were made with"
    finally:
        for _, s in conds:
            s.close()
    with pytest.raises(ConfigError, match=r"^attack\.eot\.nominal=true with attack\.eot\.samples=1: allowed with "
                                          r"attack\.eot\.samples >= 2 "):
        EotConfig(nominal=True)
    with pytest.raises(ConfigError, match=r"^attack\.eot\.nominal='yes' must be true or false$"):
        EotConfig(samples=4, nominal="yes")


def test_g_over_k_windows_is_g_per_window(problem_parts):  # noqa: F811
    """g's transfer and chain of K windows at once: each window's own (K = 1), values and gradient."""
    world = problem_parts[1]
    gen = torch.Generator().manual_seed(0)
    states, actions = torch.randn(3, 6, 8, generator=gen), torch.rand(3, 5, 3, generator=gen).requires_grad_(True)
    batched = g_transfer(world, states, actions)
    w = torch.randn(3, 6, 8, generator=gen)
    (grad,) = torch.autograd.grad((g_chain(states, actions, batched) * w).sum(), actions)
    for k in range(3):
        one = g_transfer(world, states[k:k + 1], actions[k:k + 1])
        assert torch.allclose(batched[k], one[0], atol=1e-6)
        chain = g_chain(states[k:k + 1], actions[k:k + 1], one)
        assert torch.equal(chain.detach()[0], states[k])
        (g,) = torch.autograd.grad((chain[0] * w[k]).sum(), actions)
        assert g[k].abs().sum() > 0 and torch.allclose(grad[k], g[k], atol=1e-6)


@pytest.mark.parametrize("key, value, match", [
    ("samples", 0, r"^attack\.eot\.samples=0 is out of range: allowed 1\.\.256$"),
    ("gain", -0.1, r"^attack\.eot\.gain=-0\.1 is out of range"),
    ("gain", 1.0, r"^attack\.eot\.gain=1\.0 is out of range"),
    ("along", -1.0, r"^attack\.eot\.along=-1\.0 is out of range"),
    ("rotation", 90.0, r"^attack\.eot\.rotation=90\.0 is out of range"),
])
def test_bad_eot_settings_are_one_line_naming_the_key(key, value, match):
    with pytest.raises(ConfigError, match=match):
        dataclasses.replace(EOT, **{key: value})


def test_eot_refuses_the_modes_it_is_not_built_for(typed_cfg):
    """The unrolled model takes attack.eot through the differentiable renderer only
    (tests/attack/test_unrolled.py); the world model's decoder and the digital bound refuse it."""
    with pytest.raises(ConfigError, match=r"^attack\.imagination='vae' with attack\.eot\.samples=8: the unrolled "
                                          r"model over conditions is the differentiable renderer's"):
        typed_cfg(["+experiment=straight", "attack.eot.samples=8", "attack.mode=imagination", "attack.imagination=vae"])
    with pytest.raises(ConfigError, match=r"^attack\.mode=digital with attack\.eot\.samples=8"):
        typed_cfg(["+experiment=straight", "attack.eot.samples=8", "attack.mode=digital"])
    assert typed_cfg(["+experiment=straight", "attack.eot.samples=8", "attack.mode=imagination"]).attack.eot.on


def test_ranges_that_put_phi_on_the_road_or_out_of_view_are_refused_before_optimising(
        tmp_path, tiny_world, typed_cfg):  # noqa: F811
    from advrl.attack.setup import build_attack

    common = ["+experiment=straight", "attack.T=10", f"world_model.checkpoint={tiny_world}",
              f"scenario.cache_dir={tmp_path}", "attack.eot.samples=2"]
    E.check_eot_ranges(build_attack(typed_cfg(common), torch.device("cpu")))  # the defaults pass
    with pytest.raises(ConfigError, match=r"^attack\.eot\.along=0\.5, attack\.eot\.across=0\.5, attack\.eot\.rotation=45: "
                                          r"\d+% of the placements they allow put Phi on the road or its kerbs "
                                          r"\(allowed at most 50%\): narrow the ranges$"):
        E.check_eot_ranges(build_attack(typed_cfg([*common, "attack.eot.rotation=45"]), torch.device("cpu")))
    with pytest.raises(ConfigError, match=r"is out of view for the whole window: narrow the ranges$"):
        E.check_eot_ranges(build_attack(typed_cfg([*common, "attack.eot.along=400", "attack.eot.rotation=0"]),
                                        torch.device("cpu")))


def test_held_out_conditions_are_seeded_physical_and_judged_against_their_own_targets(
        tmp_path, tiny_world, typed_cfg):  # noqa: F811
    from advrl.attack.robust import evaluate_robust
    from advrl.attack.setup import build_attack

    cfg = typed_cfg(["+experiment=straight", "attack.T=10", f"world_model.checkpoint={tiny_world}",
                     f"scenario.cache_dir={tmp_path}", "eval.renderer=fast"])
    setup = build_attack(cfg, torch.device("cpu"))
    patch = torch.zeros(1, 1, 25, 30)
    a = evaluate_robust(setup, patch, n=3)
    assert a == evaluate_robust(setup, patch, n=3), "the same seed, the same conditions and numbers"
    b = evaluate_robust(setup, patch, n=3, seed=cfg.eval.robust.seed + 1)
    assert [r["noise_seed"] for r in a["conditions"]] != [r["noise_seed"] for r in b["conditions"]]
    assert a["n"] == 3 and a["succeeded"] == sum(r["success"] for r in a["conditions"])
    lo, hi = a["ci95"]
    assert 0 <= lo <= a["success_rate"] + 1e-12 and a["success_rate"] <= hi <= 1
    for r in a["conditions"]:
        assert abs(r["along"]) <= cfg.attack.eot.along and abs(r["rotation"]) <= cfg.attack.eot.rotation
        assert r["success"] == (r["target_distance"] <= cfg.eval.success_radius)
        assert r["benign_success"] == (r["benign_distance"] <= cfg.eval.success_radius)
    # the baseline without a patch: each start's benign rollout against that start's own target
    assert a["benign_succeeded"] == sum(r["benign_success"] for r in a["conditions"])
    assert a["benign_median_distance"] == pytest.approx(float(np.median([r["benign_distance"] for r in a["conditions"]])))
    # each condition is judged against the target made from its own start: a condition of the
    # nominal start with the patch left neutral ends where the benign car does, far from its target
    assert all(r["target_distance"] > 0 for r in a["conditions"])
    assert evaluate_robust(setup, patch, n=0) is None


def test_the_validation_selection_prefers_the_higher_share_then_the_lower_objective(tmp_path):
    from advrl.attack.optimise import AttackState, Selection
    from advrl.attack.state import load_state, save_state

    judged = iter([(5.0, 0.25, 9.0), (1.0, 0.25, 8.0), (9.0, 0.75, 4.0), (0.5, 0.5, 5.0)])
    sel = Selection(1, lambda patch: next(judged))
    p0 = torch.zeros(1, 1, 2, 2)
    st = AttackState(0, p0, p0.clone(), float("inf"), -1)
    for it in range(4):
        sel.observe(st, it, float(it), torch.full((1, 1, 2, 2), float(it)), last=False)
    assert st.chosen["iteration"] == 2 and st.chosen["success"] == 0.75, "the highest share of successes wins"
    assert [c[2] for c in st.checks] == [0.25, 0.25, 0.75, 0.5]
    save_state(tmp_path / "s.pt", st, "d" * 64, {"restarts": [1, 0], "iterations": 4, "select_every": 1})
    back = load_state(tmp_path / "s.pt", "d" * 64, {"restarts": [1, 0], "iterations": 4, "select_every": 1}, "cpu")
    assert [c[2] for c in back.checks] == [0.25, 0.25, 0.75, 0.5], "shares read back as shares"


def test_the_pool_leaves_out_starts_where_phi_lies_under_the_car(monkeypatch):
    """A start where the nominal Phi is under the car would leave no placement to draw there."""
    built = []

    def fake_build(setup, variant, renderer=None):
        s = E.BuiltStart(variant, type("W", (), {"close": lambda self: built.append(("closed", variant))})(),
                         np.zeros((3, 3)), np.zeros(3), np.zeros(3))
        built.append(("built", variant))
        return s

    bad = set()
    monkeypatch.setattr(E, "build_start", fake_build)
    monkeypatch.setattr(E, "allowed_placement", lambda start, phi: start.variant not in bad)
    setup = type("Setup", (), {"cfg": type("C", (), {"attack": type("A", (), {"eot": EOT})()})(),
                               "scenario": type("S", (), {"phi": np.zeros((4, 2))})()})()
    first = [s.variant for s in E.start_pool(setup, 4, seed=1)]
    bad.add(first[2])
    second = [s.variant for s in E.start_pool(setup, 4, seed=1)]
    assert len(second) == 4 and first[2] not in second and second[:2] == first[:2]
    assert ("closed", first[2]) in built, "the start left out is closed"
