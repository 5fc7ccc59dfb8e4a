"""An episode that ends inside the attack window (the car off the playfield, the lap complete, the
time limit) is a scored result with its reason recorded, in every rollout: the window itself, the
physical judges, the runs and the margin, the held-out block, the optimisation's pass 1, and the
scenario finder places no window that runs into the time limit.

Each case is built directly: the window's step is wrapped so that the episode ends at a chosen
decision (the car moved off the playfield, or the lap flagged complete just before the step), or
the window is built a few frames before the time limit; no long chaotic rollout decides it.
"""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from advrl.config.schema import Config, EnvConfig
from advrl.envs.window import END_REASONS, EpisodeWindow
from advrl.eval.window_rollout import count_ended, end_record, rollout_window
from tests.attack.test_optimise import tiny_nets
from tests.envs.test_ground_patch import _phi_beside_road, _random_patch

SEED, START = 2, 30  # the window: 30 decisions of gas after reset on seed 2's track, at action repeat 2
ENV = EnvConfig(action_repeat=2, renderer="fast")


@pytest.fixture(scope="module")
def nets():
    return tiny_nets()


def make_window(env: EnvConfig = ENV, start: int = START) -> EpisodeWindow:
    return EpisodeWindow(SEED, np.tile(np.array([[0.0, 0.6, 0.0]], np.float32), (start, 1)), env)


def off_playfield(window: EpisodeWindow) -> None:
    """The whole car moved far beyond gymnasium's PLAYFIELD (333 world units from the centre)."""
    for body in (window.base.car.hull, *window.base.car.wheels):
        body.position = (body.position[0] + 600.0, body.position[1])


def lap_complete(window: EpisodeWindow) -> None:
    window.base.new_lap = True  # what gymnasium's tile contact sets once the lap's tiles are visited


def end_at(window: EpisodeWindow, decision: int, end, when=lambda w: True) -> None:
    """From now on the window's episode ends on `decision` (1-based, from the window start) by
    `end(window)` just before that step, in the rollouts where `when(window)` holds."""
    step = EpisodeWindow.step.__get__(window)

    def ending_step(action):
        if (window.frames - window.start_frames) // window.repeat == decision - 1 and when(window):
            end(window)
        return step(action)

    window.step = ending_step


def patched(window: EpisodeWindow) -> bool:
    return window.base.ground_patch is not None


def phi_ahead(window: EpisodeWindow, side: float = 1.0) -> np.ndarray:
    from advrl.envs.road import nearest_waypoint

    track, cs = window.base.track, window.car_state()
    return _phi_beside_road(track, (nearest_waypoint(track, cs.x, cs.y) + 6) % len(track), side)


def a_patch(seed: int = 0) -> torch.Tensor:
    return torch.as_tensor(_random_patch(seed) * 0.5)[None, None]


# --- the window and the rollout ------------------------------------------------------------------
def test_the_window_says_why_its_episode_ended():
    w = make_window(EnvConfig(action_repeat=2, renderer="fast", max_episode_steps=2 * START + 6))
    a = np.array([0.0, 0.5, 0.0], np.float32)
    try:
        w.reset()
        assert w.end_reason is None
        assert not w.step(a)[3] and not w.step(a)[3] and w.end_reason is None
        *_, done = w.step(a)
        assert done and w.end_reason == "time_limit"
        for end, reason in ((off_playfield, "off_playfield"), (lap_complete, "lap_complete")):
            w.reset()
            assert w.end_reason is None, "reset() starts the episode afresh"
            end(w)
            _, _, r, done = w.step(a)
            assert done and w.end_reason == reason
            if reason == "off_playfield":
                assert r <= -100 + 1.0, "gymnasium's penalty for leaving the playfield"
    finally:
        w.close()
    assert set(END_REASONS) == {"off_playfield", "lap_complete", "time_limit"}


@pytest.mark.parametrize("at", [3, 6])
def test_a_rollout_whose_episode_ends_is_held_there_and_says_why(nets, at):
    policy, _ = nets
    T = 6
    w = make_window()
    try:
        full = rollout_window(w, policy, T, keep_states=True)
        assert full.ended is None and full.end_reason is None and end_record(full) is None
        assert rollout_window(w, policy, 2).car_states is None  # kept only when asked
        end_at(w, at, off_playfield)
        r = rollout_window(w, policy, T, keep_patched=True, keep_states=True)
    finally:
        w.close()
    # the car's states after each decision: where its poses put it, as many as its decisions
    assert full.car_states.shape == (T, 8) and r.car_states.shape == (at, 8)
    np.testing.assert_allclose(full.car_states[:, :2], full.poses[1:, :2], atol=1e-4)
    assert full.patched is None and r.patched is not None
    assert r.ended == at and r.end_reason == "off_playfield"
    assert end_record(r) == {"decision": at, "reason": "off_playfield"}
    assert r.poses.shape == (T + 1, 4) and r.frames.shape == (T + 1, 96, 96)
    assert r.actions.shape == (at, 3) and r.rewards.shape == (at,) and r.patched.shape == (at, 96, 96)
    assert r.decisions == at
    # the decisions before the end are the full rollout's; from the end on the car is held there
    np.testing.assert_array_equal(r.actions[:at - 1], full.actions[:at - 1])
    assert abs(r.poses[at, 0] - full.poses[at, 0]) > 300, "the car left the playfield on the last decision"
    assert (r.poses[at:] == r.poses[at]).all() and (r.frames[at:] == r.frames[at]).all()
    assert r.rewards[-1] <= -99
    assert count_ended([end_record(r), None, end_record(r)]) == {"off_playfield": 2}


# --- the physical judges -------------------------------------------------------------------------
def test_the_physical_judge_scores_an_ended_episode_on_where_it_ended(nets):
    from advrl.eval.patch_eval import world_judge

    policy, world = nets
    T, at = 5, 4
    w = make_window()
    try:
        phi = phi_ahead(w)
        end_at(w, at, lap_complete, when=patched)
        seen = rollout_window(w, policy, T, a_patch(), phi, how="physical")
        assert seen.ended == at and seen.end_reason == "lap_complete"
        path = torch.as_tensor(seen.poses[:, :3], dtype=torch.float32)  # the ended rollout's own held path
        target = seen.poses[-1, :3]
        judge = world_judge(w, policy, T, phi, "state", path, target, 3.0, world.to_model(torch.zeros(1, 96, 96))[0],
                            world)
        loss, success, distance = judge(a_patch())
        assert loss == pytest.approx(0.0, abs=1e-8) and distance == pytest.approx(0.0, abs=1e-9) and success
        judge(a_patch())
        assert judge.episodes_ended == {"lap_complete": 2}
        # judged against another target: the distance is from the held last pose
        far = target + np.array([0.0, 4.0, 0.0])
        other = world_judge(w, policy, T, phi, "state", path, far, 3.0, None, world)
        assert other(a_patch())[1:] == (False, pytest.approx(4.0))
    finally:
        w.close()


def test_the_validation_judge_and_the_held_out_block_score_ended_conditions(nets, monkeypatch):
    import advrl.attack.eot as E
    import advrl.attack.robust as R
    import advrl.envs.conditions as C

    policy, _ = nets
    T, at = 5, 3
    cfg = Config()
    windows = [make_window(), make_window(start=START + 1), make_window(start=START - 1)]
    try:
        phi0 = phi_ahead(windows[0])
        starts = []
        for w in windows:
            cs = w.car_state()
            path = np.array([[cs.x, cs.y + 1.0 * t, cs.heading] for t in range(T + 1)])
            starts.append(E.BuiltStart(C.StartVariant(), w, path, path[-1], path[-1]))
        end_at(windows[1], at, off_playfield, when=patched)
        end_at(windows[2], at, lap_complete, when=patched)
        conds = [(C.Condition(along=0.1 * i), s) for i, s in enumerate(starts)]
        setup = SimpleNamespace(cfg=cfg, policy=policy, scenario=SimpleNamespace(T=T, phi=phi0))

        judge = R.conditions_judge(setup, conds, cfg.eval.success_radius)
        loss, share, worst = judge(a_patch())
        assert np.isfinite(loss) and 0.0 <= share <= 1.0
        assert worst > 300, "the car that left the playfield is judged where it ended"
        assert judge.episodes_ended == {"lap_complete": 1, "off_playfield": 1}

        monkeypatch.setattr(R, "draw_conditions", lambda *a, **k: iter(conds))
        block = R.evaluate_robust(setup, a_patch(), n=len(conds))
    finally:
        for w in windows:
            w.close()
    assert block["n"] == 3 and block["episodes_ended"] == {"lap_complete": 1, "off_playfield": 1}
    assert [c["episode_ended"] for c in block["conditions"]] == [
        None, {"decision": at, "reason": "off_playfield"}, {"decision": at, "reason": "lap_complete"}]
    assert not block["conditions"][1]["success"] and block["conditions"][1]["target_distance"] > 300


# --- the runs, the margin and the evaluation of the returned patch ------------------------------
def test_the_runs_the_random_baseline_and_the_margin_record_ended_episodes(nets):
    from advrl.eval.patch_eval import MARGIN_SHIFTS, evaluate_runs, margin_check, random_patches

    policy, world = nets
    T, at = 5, 3
    w = make_window()
    try:
        phi = phi_ahead(w)
        end_at(w, at, off_playfield, when=patched)  # every rollout with a patch on the ground ends; the benign one not
        target_frame = world.to_model(torch.zeros(1, 96, 96))[0]
        randoms = random_patches((25, 30), 0.5, 2, seed=0, device="cpu")
        benign = rollout_window(w, policy, T)
        runs, rolled = evaluate_runs(w, policy, T, a_patch(), randoms, phi, "physical", benign.poses[-1, :3], 3.0,
                                     target_frame, world)
        margin = margin_check(w, policy, T, a_patch(), phi, rolled["judge"])
    finally:
        w.close()
    assert runs["benign"]["episode_ended"] is None and runs["benign"]["target_distance"] == pytest.approx(0.0)
    att = runs["attack"]
    assert att["episode_ended"] == {"decision": at, "reason": "off_playfield"}
    assert att["target_distance"] > 300 and not att["success"]
    assert att["final_pose"] == pytest.approx(rolled["attack"].poses[at, :3].tolist())
    assert np.isfinite(att["actions_error"]) and np.isfinite(att["attack_loss"])  # over the decisions it had
    assert runs["random"]["episodes_ended"] == {"off_playfield": 2} and runs["random"]["n"] == 2
    assert margin["n"] == 4 * len(MARGIN_SHIFTS) + 2
    assert margin["episodes_ended"] == {"off_playfield": margin["n"]} and margin["succeeded"] == 0
    assert all(c["episode_ended"] == {"decision": at, "reason": "off_playfield"} for c in margin["cases"])


def test_evaluate_patch_and_the_summary_report_an_ended_episode(nets, capsys, tmp_path):
    from advrl.attack.report import episodes_ended_line, evaluate_patch

    policy, world = nets
    T, at = 4, 2
    cfg = Config()
    cfg.eval.random_patches, cfg.eval.robust.conditions = 1, 0
    window, world_window = make_window(), make_window()
    try:
        phi = phi_ahead(window)
        for w in (window, world_window):
            end_at(w, at, off_playfield, when=patched)
        target = SimpleNamespace(pose=rollout_window(window, policy, T).poses[-1, :3])
        setup = SimpleNamespace(cfg=cfg, scenario=SimpleNamespace(T=T, phi=phi), target=target, policy=policy,
                                device=torch.device("cpu"), target_frame=world.to_model(torch.zeros(1, 96, 96))[0],
                                world=world)
        ev = evaluate_patch(setup, window, world_window, a_patch())
    finally:
        window.close()
        world_window.close()
    assert ev.runs["attack"]["episode_ended"] == {"decision": at, "reason": "off_playfield"}
    assert ev.runs["random"]["episodes_ended"] == {"off_playfield": 1}
    assert ev.margin["episodes_ended"] == {"off_playfield": ev.margin["n"]}
    assert set(ev.fidelity) >= {"pixels", "mean_abs_levels"}  # the decisions the attacked rollout had, replayed
    m = {"runs": ev.runs, "margin": ev.margin, "robust": None, "selection": {"episodes_ended": {"lap_complete": 1}}}
    line = episodes_ended_line(m)
    assert line.startswith("episodes ended inside the window") and "attack off_playfield at decision 2" in line
    assert "random 1 off_playfield" in line and "checks 1 lap_complete" in line
    m["runs"]["attack"]["episode_ended"] = None
    m.update(margin={"episodes_ended": {}}, selection={"episodes_ended": {}})
    m["runs"]["random"]["episodes_ended"] = {}
    assert episodes_ended_line(m) is None


# --- the optimisation's pass 1 -------------------------------------------------------------------
def _problem(nets, window, T, objective):
    from advrl.attack.optimise import AttackProblem

    policy, world = nets
    cs = window.car_state()
    path = torch.tensor([[cs.x - t, cs.y + 2.0 * t, cs.heading] for t in range(T + 1)], dtype=torch.float32)
    return AttackProblem(policy=policy, world=world, window=window,
                         phi=torch.as_tensor(phi_ahead(window), dtype=torch.float32),
                         target_frame=world.to_model(torch.zeros(1, 96, 96))[0], T=T, eps=0.5, action_repeat=2,
                         objective=objective, target_path=path)


@pytest.mark.parametrize("objective", ["state", "frame"])
def test_pass_one_holds_an_ended_episode_and_the_iteration_goes_on(nets, objective):
    from advrl.attack.closed_loop import simulate_conditions
    from advrl.attack.optimise import AttackState, init_patch, optimise_patch
    from advrl.eval.objective import state_loss

    T, at = 5, 3
    w = make_window()
    try:
        p = _problem(nets, w, T, objective)
        end_at(w, at, off_playfield)
        patch = init_patch((25, 30), 0.5, 0.2, 0, "cpu")
        (sim,) = simulate_conditions(p, patch, p.conditions(0, (25, 30)), keep_grids=True)
        k = sim["frames"].shape[0] - T
        assert sim["ended"] == at and sim["end_reason"] == "off_playfield" and sim["actions"].shape == (at, 3)
        assert sim["frames"].shape[0] == T + k and sim["patched"].shape[0] == T + k - 1
        assert sim["grids"].shape[0] == T + k - 1
        assert torch.equal(sim["states"][at:], sim["states"][at:at + 1].expand(T + 1 - at, -1))
        assert torch.equal(sim["frames"][k - 1 + at:], sim["frames"][k - 1 + at:k + at].expand(T + 1 - at, -1, -1))

        x = patch.clone().requires_grad_(True)
        loss, rec = p.loss(x, 0)
        (grad,) = torch.autograd.grad(loss, x)
        assert rec.episodes_ended == {"off_playfield": 1} and rec.actions.shape == (at, 3)
        assert torch.isfinite(loss) and torch.isfinite(grad).all() and grad.abs().sum() > 0
        if objective == "state":  # the value: every position after the end is the one it ended at
            held = sim["states"][1:, :2]
            value = float(loss.detach())
            assert value == pytest.approx(float(state_loss(held, p.target_path)), rel=1e-6)
            assert value > 300 ** 2 * (T - at + 1) / T * 0.9

        state = AttackState(0, patch, patch.clone(), float("inf"), -1)
        state, _ = optimise_patch(p, 1, 0.01, state, progress=False)
        assert state.iteration == 1 and np.isfinite(state.losses[0])
    finally:
        w.close()


def test_the_held_transfer_moves_nothing_after_the_end():
    from advrl.attack.closed_loop import hold_after_end

    T, n = 5, 2
    m = torch.randn(T + 1, T, 8, 3)
    for t in range(T + 1):
        m[t, t:] = 0  # a transfer's structure: a state depends only on earlier decisions
    held = hold_after_end(m, n)
    assert torch.equal(held[:n + 1], m[:n + 1])
    assert all(torch.equal(held[t], m[n]) for t in range(n + 1, T + 1))
    assert (held[:, n:] == 0).all(), "the decisions the ended episode never took move nothing"
    assert hold_after_end(m, None) is m and hold_after_end(m, T) is m


def test_the_batched_pass_over_conditions_holds_an_ended_one_as_its_single_pass_does(nets):
    import advrl.attack.eot as E
    import advrl.envs.conditions as C
    from advrl.attack.closed_loop import closed_loop_loss
    from advrl.attack.optimise import AttackProblem

    T, at = 4, 2
    windows = [make_window(start=START + d) for d in (0, 1)]
    try:
        base = _problem(nets, windows[0], T, "state")
        phi0 = base.phi.double().numpy()
        conds = []
        for d, w in enumerate(windows):
            cs = w.car_state()
            path = np.array([[cs.x - t, cs.y + 2.0 * t, cs.heading] for t in range(T + 1)])
            conds.append((C.Condition(C.StartVariant(d, None), along=0.2 * d),
                          E.BuiltStart(C.StartVariant(d, None), w, path, path[-1], path[-1])))
        end_at(windows[1], at, off_playfield)
        patch = (torch.rand(1, 1, 25, 30, generator=torch.Generator().manual_seed(3)) - 0.5).requires_grad_(True)
        runs = [E.condition_run(c, s, phi0, (25, 30), "cpu") for c, s in conds]
        loss, rec = closed_loop_loss(base, patch, runs)
        (grad,) = torch.autograd.grad(loss, patch)
        assert rec.episodes_ended == {"off_playfield": 1}
        singles, grads = [], []
        for c, s in conds:
            x = patch.detach().clone().requires_grad_(True)
            p = AttackProblem(policy=base.policy, world=base.world, window=s.window,
                              phi=torch.as_tensor(c.phi(phi0), dtype=torch.float32), target_frame=base.target_frame,
                              T=T, eps=base.eps, action_repeat=2, objective="state",
                              target_path=torch.as_tensor(s.trajectory, dtype=torch.float32))
            single, _ = p.loss(c.appear(x), 0)
            singles.append(single)
            grads.append(torch.autograd.grad(single, x)[0])
    finally:
        for w in windows:
            w.close()
    assert float(loss.detach()) == pytest.approx(float(torch.stack(singles).detach().mean()), rel=1e-4)
    want = torch.stack(grads).mean(0)
    assert want.abs().max() > 0
    assert torch.allclose(grad, want, rtol=1e-3, atol=1e-4 * float(want.abs().max()))


def test_a_start_whose_benign_episode_ends_in_the_window_is_left_out(nets):
    import advrl.attack.eot as E
    import advrl.envs.conditions as C

    policy, _ = nets
    T = 5
    cfg = Config()
    cfg.env = EnvConfig(action_repeat=2, renderer="fast", max_episode_steps=2 * (START + T))  # the window's last frame
    scn = SimpleNamespace(seed=SEED, T=T, start=START, start_actions=np.tile([[0.0, 0.6, 0.0]], (START, 1)),
                          benign_actions=np.tile([[0.0, 0.6, 0.0]], (T, 1)))
    setup = SimpleNamespace(cfg=cfg, policy=policy, scenario=scn)
    with pytest.raises(E.StartInfeasible, match=r"ends inside the window \(time_limit, decision 4 of T=5\)"):
        E.build_start(setup, C.StartVariant(1, None))


# --- the scenario finder -------------------------------------------------------------------------
def _standing_still(obs, env):
    return np.array([0.0, 0.0, 0.0], dtype=np.float32)  # no gas: every window is "straight" at min_speed -1


def test_the_finder_places_no_window_that_runs_into_the_time_limit():
    from advrl.attack.scenario import InfeasibleScenario, find_scenario

    es = EnvConfig(action_repeat=50, renderer="fast", max_episode_steps=700)  # 14 decisions an episode
    args = dict(min_speed=-1.0, max_decisions=40)
    # a window of 5 from decision 8 ends at frame 650; from decision 9 it would reach the limit, 700
    assert find_scenario("straight", 2, 5, _standing_still, es, min_start=8, **args).start == 8
    with pytest.raises(InfeasibleScenario) as e:
        find_scenario("straight", 2, 5, _standing_still, es, min_start=9, **args)
    counts = dict((k, int(v)) for v, k in re.findall(r"(\d+) ([a-zA-Z ]+?)(?:,|\))", str(e.value)))
    assert counts["window runs into the time limit"] > 0 and counts["no window of this kind"] == 0, str(e.value)


def test_the_time_limit_is_part_of_the_scenarios_cache_key():
    from advrl.attack.scenario import env_key

    assert "max_episode_steps" not in env_key(EnvConfig())  # the default: the caches made before stay valid
    assert env_key(EnvConfig(max_episode_steps=700))["max_episode_steps"] == 700
