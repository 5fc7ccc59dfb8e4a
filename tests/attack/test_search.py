"""attack.mode=search: the gradient-free search in the simulator. It lowers its own loss inside the
eps box, spends exactly attack.queries, rolls a population through one policy batch per decision
(candidates x conditions with EOT), resumes bit for bit, returns the patch its physical judge
chose, refuses bad settings in one line, and attacks a black-box policy without a world model,
from Python and from the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from advrl.attack.optimise import AttackState, EarlyStop, Selection, init_patch
from advrl.attack.search import (
    SearchProblem,
    block_of_cell,
    rollout_candidates,
    schedule,
    search_patch,
    square_side,
)
from advrl.attack.state import load_state, save_state
from advrl.config.schema import ConfigError, EnvConfig, EotConfig, SearchConfig
from advrl.envs.conditions import NOMINAL, ConditionSampler, StartVariant
from advrl.envs.window import EpisodeWindow
from tests.attack.test_optimise import tiny_nets
from tests.conftest import REPO

T = 4
EPS = 0.5
HW = (25, 30)
ENV = EnvConfig(action_repeat=2, renderer="fast")
GAS = np.array([[0.0, 0.6, 0.0]], np.float32)


@pytest.fixture(scope="module")
def world():
    """(policy, Phi (4, 2), target path (T + 1, 3)): the tiny seeded policy on seed 2's track, a
    Phi ahead-left of the car in view at the start, a target drifting left of the car."""
    policy, _ = tiny_nets()
    probe = EpisodeWindow(2, np.tile(GAS, (30, 1)), ENV)
    cs = probe.car_state()
    probe.close()
    fwd = np.array([-np.sin(cs.heading), np.cos(cs.heading)])
    left = np.array([-fwd[1], fwd[0]])
    c = np.array([cs.x, cs.y]) + 15 * fwd + 10 * left
    phi = np.array([c + 5 * fwd - 4 * left, c + 5 * fwd + 4 * left, c - 5 * fwd + 4 * left, c - 5 * fwd - 4 * left])
    path = np.array([[cs.x - 2.0 * t, cs.y + 2.0 * t, cs.heading] for t in range(T + 1)])
    return policy, phi, path


def start_window(start):
    """Start i of the tests' pool: the window after 30 + i decisions of gas (None: 30)."""
    return EpisodeWindow(2, np.tile(GAS, (30 + (start or 0), 1)), ENV)


def problem(world, queries, policy=None, **settings) -> SearchProblem:
    base, phi, path = world
    return SearchProblem(policy=policy or base, window=start_window, phi=phi, target_path=path, T=T, eps=EPS,
                         patch_hw=HW, settings=SearchConfig(**settings), queries=queries, seed=0)


def fresh(seed=0) -> AttackState:
    p0 = init_patch(HW, EPS, 1.0, seed, "cpu")
    return AttackState(iteration=0, patch=p0, best_patch=p0.clone(), best_loss=float("inf"), best_iteration=-1)


def run(p, state, **kw):
    try:
        return search_patch(p, state, progress=False, **kw)[0]
    finally:
        p.close()


def test_the_square_search_lowers_its_loss_inside_the_box_on_exactly_its_queries(world):
    p0 = fresh().patch
    state = run(problem(world, 24, population=4, square_size=0.3), fresh())
    assert state.iteration == 6 and state.optimiser["queries"] == 24  # 6 steps of 4 rollouts
    losses = state.losses
    assert all(b <= a for a, b in zip(losses, losses[1:], strict=False)), "the incumbent only gets better"
    assert losses[-1] < losses[0], losses
    assert float(state.patch.abs().max()) <= EPS
    changed = state.patch != p0
    assert changed.any() and (state.patch[changed].abs() == EPS).all(), "a square sets its cells to -eps or +eps"
    # the loss is the rollout itself: the kept patch rolled out again scores the same (alone, not in
    # a batch of 4: the policy's last bits differ with the batch size)
    again, _ = rollout_candidates(p := problem(world, 24), [state.patch], [(None, NOMINAL)])
    p.close()
    assert again[0] == pytest.approx(losses[-1], abs=1e-3) and state.best_loss == losses[-1]


def test_nes_moves_coarse_blocks_first_then_every_cell_inside_the_box(world):
    grey = torch.zeros(1, 1, *HW)
    seen = {}
    state = run(problem(world, 16, population=4, method="nes", resolutions=[[5, 6], [25, 30]]),
                AttackState(iteration=0, patch=grey, best_patch=grey.clone(), best_loss=float("inf"), best_iteration=-1),
                save=lambda st: seen.setdefault(st.iteration, st.patch.clone()), save_every=1)
    assert state.iteration == 4 and state.optimiser["queries"] == 16
    coarse = seen[2][0, 0]  # after the 5 x 6 stage's two steps: one value per 5 x 5 block of cells
    blocks = coarse.reshape(5, 5, 6, 5).permute(0, 2, 1, 3).reshape(30, 25)
    assert coarse.abs().max() > 0 and torch.equal(blocks, blocks[:, :1].expand(-1, 25))
    fine = (state.patch - seen[2])[0, 0]
    assert len(torch.unique(fine[:5, :5])) > 1, "the 25 x 30 stage moves cells of a block apart"
    assert float(state.patch.abs().max()) <= EPS and state.best_loss <= min(state.losses)


@pytest.mark.parametrize("queries, samples, population, stages", [(24, 1, 4, 1), (11, 1, 4, 2), (30, 3, 4, 3),
                                                                  (7, 1, 8, 3), (2000, 1, 8, 3), (64, 8, 8, 1)])
def test_the_schedule_spends_exactly_the_queries(queries, samples, population, stages):
    steps = schedule(queries, samples, population, stages)
    assert sum(s.candidates for s in steps) * samples == queries
    assert all(1 <= s.candidates <= population and 0 <= s.progress < 1 for s in steps)
    shares = [sum(s.candidates for s in steps if s.stage == g) for g in range(stages)]
    assert max(shares) - min(shares) <= 1 and [s.stage for s in steps] == sorted(s.stage for s in steps)


def test_the_square_schedule_and_the_blocks():
    s = SearchConfig(square_size=0.5)
    assert square_side(s, (10, 12), 0.0) == 8 and square_side(s, (10, 12), 0.9) == 1  # sqrt(0.5 * 120), then halved 9 times
    assert square_side(s, (5, 6), 0.003) == 3  # sqrt(0.5 / 2 * 30 blocks)
    cells = block_of_cell((5, 6), HW)
    assert cells.shape == HW and cells[0, 0] == 0 and cells[4, 4] == 0 and cells[5, 5] == 7 and cells[-1, -1] == 29


class Counting(torch.nn.Module):
    """The tiny policy, counting its calls and their batch sizes."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.batches = inner, []

    def act(self, obs):
        self.batches.append(int(obs.shape[0]))
        return self.inner.act(obs)


def test_a_population_goes_through_one_policy_batch_per_decision(world):
    policy = Counting(world[0])
    state = run(problem(world, 8, policy=policy, population=4), fresh())
    assert state.iteration == 2 and policy.batches == [4] * (2 * T)


def eot_problem(world, policy, queries, **settings) -> SearchProblem:
    """The tests' search over conditions: a pool of two starts (30 and 31 decisions of gas), two
    conditions per candidate."""
    from advrl.attack.eot import BuiltStart

    _, phi, path = world
    starts = [BuiltStart(StartVariant(), start_window(0), path, path[-1], path[-1]),
              BuiltStart(StartVariant(1, 7), start_window(1), path + 0.5, path[-1] + 0.5, path[-1])]
    p = problem(world, queries, policy=policy, **settings)
    p.starts, p.sampler, p.samples = starts, ConditionSampler(EotConfig(samples=2, starts=2, start_shift=1)), 2
    return p


def test_with_eot_candidates_times_conditions_go_through_one_batch_and_the_incumbent_again(world):
    policy = Counting(world[0])
    p = eot_problem(world, policy, 12, population=3)
    try:
        state = run(p, fresh())
    finally:
        for s in p.starts:
            s.close()
    assert state.iteration == 2 and state.optimiser["queries"] == 12
    assert policy.batches == [6] * (2 * T), "3 candidates x 2 conditions per decision"
    assert float(state.patch.abs().max()) <= EPS


def judge_of(calls):
    """The 'world': a judged patch's final distance is its mean gray away from 0.3, times 20."""

    def judge(patch):
        calls.append(patch.clone())
        d = abs(float(patch.mean()) - 0.3) * 20
        return d * d, d <= 3.0, d

    return judge


# (nes in the slow set: the resume mechanism is the same; square keeps it in the default run)
@pytest.mark.parametrize("method", ["square", pytest.param("nes", marks=pytest.mark.slow)])
def test_a_resumed_search_is_the_uninterrupted_one_bit_for_bit(world, tmp_path, method):
    settings = dict(population=4, method=method, resolutions=[[5, 6], [25, 30]])
    schedule_ = {"restarts": [1, 0], "iterations": 6, "select_every": 2}
    full = run(problem(world, 24, **settings), fresh(), selection=Selection(2, judge_of([])))

    class Killed(Exception):
        pass

    def save_and_die(st):
        save_state(tmp_path / "s.pt", st, "d", schedule_)
        if st.iteration == 4:
            raise Killed

    with pytest.raises(Killed):
        run(problem(world, 24, **settings), fresh(), selection=Selection(2, judge_of([])), save=save_and_die,
            save_every=2)
    half = load_state(tmp_path / "s.pt", "d", schedule_, "cpu", patch_shape=(1, 1, *HW))
    assert half.iteration == 4
    resumed = run(problem(world, 24, **settings), half, selection=Selection(2, judge_of([])))  # fresh simulators
    assert resumed.losses == full.losses and resumed.checks == full.checks
    assert torch.equal(resumed.patch, full.patch) and torch.equal(resumed.returned_patch()[0], full.returned_patch()[0])
    assert resumed.optimiser["queries"] == full.optimiser["queries"] == 24


def test_the_patch_returned_is_the_judged_one_and_a_judged_success_stops_the_search(world):
    calls = []
    state = run(problem(world, 24, population=4, square_size=0.3), fresh(), selection=Selection(2, judge_of(calls)))
    assert len(calls) == len(state.checks) == 3  # steps 2, 4 and 6
    best = min(range(3), key=lambda i: state.checks[i][1])
    assert torch.equal(state.returned_patch()[0], calls[best]) and state.returned_patch()[1] == state.checks[best][0]
    # the patch the search keeps is what is judged: the incumbent after the period's last step
    assert torch.equal(calls[-1], state.patch)

    stop = EarlyStop(after_success=1, within=float("inf"))
    stopped = run(problem(world, 24, population=4), fresh(), selection=Selection(2, judge_of([])), stop=stop)
    assert stopped.stopped == "after_success" and stopped.iteration == 2 and stopped.optimiser["queries"] == 8


@pytest.mark.parametrize("overrides, words", [
    (["attack.mode=bogus"], "attack.mode='bogus' is not allowed: choose one of closed_loop, imagination, search"),
    (["attack.queries=100"], "attack.queries=100 with attack.mode=closed_loop: the query budget is attack.mode=search's"),
    (["attack.mode=imagination", "attack.queries=100"], "attack.queries=100 with attack.mode=imagination"),
    (["attack.mode=search", "attack.queries=0"], "attack.queries=0 is out of range: allowed >= 1"),
    (["attack.mode=search", "attack.search.method=cma"], "attack.search.method='cma' is not allowed: choose one of "
                                                         "square, nes"),
    (["attack.mode=search", "attack.search.loss=reward"], "attack.search.loss='reward' is not allowed"),
    (["attack.mode=search", "attack.search.population=0"], "attack.search.population=0 is out of range: allowed 1..256"),
    (["attack.mode=search", "attack.search.method=nes", "attack.search.population=1"],
     "attack.search.population=1 is out of range: allowed 2..256"),
    (["attack.mode=search", "attack.search.square_size=0"], "attack.search.square_size=0.0 is out of range"),
    (["attack.mode=search", "attack.search.sigma=-1"], "attack.search.sigma=-1.0 is out of range"),
    (["attack.mode=search", "attack.search.lr=0"], "attack.search.lr=0.0 is out of range"),
    (["attack.mode=search", "attack.search.resolutions=[[30,30]]"],
     "attack.search.resolutions has [30, 30]: allowed at most attack.patch_hw=[25, 30]"),
    (["attack.mode=search", "attack.search.resolutions=[[10,12],[5,6]]"],
     "attack.search.resolutions=[[10, 12], [5, 6]]: allowed coarse to fine"),
    (["attack.mode=search", "attack.search.resolutions=[[5]]"], "each stage must be [height, width]"),
    (["attack.mode=search", "attack.search.resolutions=[]"], "attack.search.resolutions=[] is empty"),
    (["attack.mode=search", "attack.objective=frame"], "attack.objective='frame' with attack.mode=search: allowed "
                                                       "'state': the search scores the real poses"),
    (["attack.mode=search", "attack.select=loss"], "attack.select='loss' with attack.mode=search: allowed 'physical'"),
    (["attack.mode=search", "attack.eot.samples=2", "attack.eot.workers=2"],
     "attack.eot.workers=2 with attack.mode=search: allowed 1"),
    (["attack.mode=search", "attack.eot.samples=8", "attack.queries=100"],
     "attack.queries=100 with attack.eot.samples=8: allowed a multiple of 8"),
])
def test_bad_search_settings_are_one_line_naming_the_value(typed_cfg, overrides, words):
    with pytest.raises(ConfigError) as e:
        typed_cfg(["+experiment=straight", *overrides])
    assert words in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_search_settings_resolve_and_leave_the_other_modes_alone(typed_cfg):
    a = typed_cfg(["+experiment=straight", "attack.mode=search"]).attack
    assert a.queries == 2000 and a.search.stages(a.patch_hw) == [(25, 30)]
    assert typed_cfg(["+experiment=straight"]).attack.queries is None
    eot = typed_cfg(["+experiment=straight", "attack.mode=search", "attack.eot.samples=8", "attack.queries=800"])
    assert eot.attack.eot.on and eot.attack.queries == 800


def test_the_search_keys_keep_the_digests_of_runs_made_before_them(typed_cfg):
    """attack.queries and attack.search are left out of another mode's digest (results and saved
    states made before they existed keep theirs); under mode=search they are part of the job."""
    from advrl.io.digest import config_digest, without_keys

    now = typed_cfg(["+experiment=straight"]).as_dict()
    assert config_digest(now) == config_digest(without_keys(now, ["attack.queries", "attack.search"]))
    unused = typed_cfg(["+experiment=straight", "attack.search.method=nes"]).as_dict()
    assert config_digest(unused) == config_digest(now)
    search = [config_digest(typed_cfg(["+experiment=straight", "attack.mode=search", *o]).as_dict())
              for o in ([], ["attack.search.method=nes"], ["attack.queries=4000"])]
    assert len(set(search)) == 3


class BlackBoxA2C(torch.nn.Module):
    """The shipped A2C as a black box: its answers through NumPy (no gradient), no parameters of
    its own to differentiate."""

    def __init__(self):
        from advrl.policy.checkpoint import load_policy
        from advrl.policy.config import ASSET_CHECKPOINT

        super().__init__()
        self._net = [load_policy("a2c", ASSET_CHECKPOINT)]  # a list: not the module's parameters

    def act(self, obs):
        with torch.no_grad():
            return torch.from_numpy(self._net[0].act(obs).cpu().numpy().copy())


def test_a_policy_without_gradients_is_refused_by_closed_loop_naming_search_and_attacked_by_it(typed_cfg):
    from advrl.attack.setup import load_policy
    from advrl.policy.custom import PolicyError

    custom = ["+experiment=straight", "policy=custom", f"policy._target_={__name__}.BlackBoxA2C"]
    with pytest.raises(PolicyError) as e:
        load_policy(typed_cfg(custom), "cpu")
    assert "attack.mode=search attacks a policy that is not" in str(e.value) and "\n" not in str(e.value)
    policy, _ = load_policy(typed_cfg([*custom, "attack.mode=search"]), "cpu")
    assert policy.act(torch.zeros(2, 4, 96, 96)).shape == (2, 3)


def test_a_black_box_function_is_attacked_from_python_without_a_world_model(tmp_path):
    import advrl
    from advrl.policy.custom import ActPolicy

    cfg = advrl.compose("+experiment=smoke", f"scenario.cache_dir={tmp_path}")
    a2c = advrl.load_policy(cfg)
    scenario = advrl.find_scenario("straight", 2, cfg, policy=a2c)
    black_box = ActPolicy(lambda obs: torch.from_numpy(a2c.act(obs).numpy().copy()))  # no gradient through NumPy
    with advrl.PhysicalPatchAttack(black_box, None, scenario, config=cfg, mode="search", queries=8) as attack:
        assert attack.world_window.base.renderer == "gymnasium"  # the judge's world
        result = attack.generate(progress=False)
        metrics = attack.metrics(result, attack.evaluate(result.patch))
    assert metrics["mode"] == "search" and metrics["world_model"] is None
    assert metrics["search"]["queries_used"] == 8 and metrics["selection"]["checks"] >= 1
    assert metrics["runs"]["attack"]["target_distance"] == pytest.approx(metrics["search"]["best_judged_distance"])
    assert float(result.patch.abs().max()) <= cfg.attack.eps
    with pytest.raises(ConfigError, match="attack.mode=closed_loop needs the world model"):
        advrl.PhysicalPatchAttack(black_box, None, scenario, config=cfg)


def test_the_cli_searches_a_black_box_policy_with_no_world_model_and_writes_metrics(tmp_path):
    run_dir = tmp_path / "run"
    args = ["+experiment=smoke", "attack.mode=search", "attack.queries=8", "policy=custom",
            f"policy._target_={__name__}.BlackBoxA2C", f"world_model.checkpoint={tmp_path / 'nowhere'}",
            f"scenario.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={run_dir}"]
    done = subprocess.run([sys.executable, "-m", "advrl.run", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert done.returncode == 0, done.stderr[-2000:]
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["mode"] == "search" and m["world_model"] is None and "world_model.checkpoint" not in m["inputs"]
    assert m["search"]["queries_used"] == 8 and m["selection"]["by"] == "physical"
    assert (run_dir / "patch.npy").is_file() and (run_dir / "attack_state.pt").is_file()
