"""attack.mode=ensemble: its members in turn, through the gradient optimiser and the search, judged by
one judge; it returns the member whose patch is judged best (ties: the earlier one), warm-starts a
member from the best judged patch so far, ends at a member's judged success, resumes in the member it
was in to the uninterrupted run's patch, refuses bad members in one line, and writes its block into
metrics.json from the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from advrl.attack.ensemble import (
    EnsembleState,
    Member,
    ensemble_record,
    ensemble_result,
    ensemble_timing,
    run_members,
)
from advrl.attack.optimise import EarlyStop, IterationRecord, Selection, optimise_patch
from advrl.attack.search import search_patch
from advrl.attack.state import load_state, save_state
from advrl.config.schema import AttackConfig, ConfigError
from tests.attack.ensemble_resume import assert_the_uninterrupted_run, kill_in_the_search_and_resume
from tests.attack.test_search import HW, fresh, judge_of, problem, world  # noqa: F401  (world: the tiny track's fixture)
from tests.conftest import REPO

SCHEDULE = {"restarts": [1, 0], "iterations": 0, "select_every": 2}


class MeanProblem:
    """A tiny differentiable problem: the patch's mean gray pulled towards `goal` (its squared
    distance, x 400); the judge (`judge_of`) calls a mean of 0.3 the target."""

    mode, eps = "closed_loop", 0.5

    def __init__(self, goal: float):
        self.goal = goal

    def loss(self, patch, it):
        loss = 400 * (patch.mean() - self.goal) ** 2
        return loss, IterationRecord(float(loss.detach()), np.zeros((1, 3), np.float32))


def gradient_member(goal, iterations, judge, stop=None, name="closed_loop", starts=None, lr=0.05) -> Member:
    """Adam (step `lr`) on `MeanProblem(goal)` for `iterations`, judged by `judge` every 2
    (`starts`: collects the patch each run begins from)."""

    def run(state, on_it, save):
        if starts is not None:
            starts.append(state.patch.clone())
        return optimise_patch(MeanProblem(goal), iterations, lr, state, on_it, save=save, save_every=2,
                              selection=Selection(2, judge), stop=stop, progress=False)

    return Member(name, run, iterations)


def search_member(world, queries, judge, stop=None, starts=None) -> Member:  # noqa: F811
    """The Square search on the tiny track for `queries` (4 a step), judged by `judge` every 2 steps."""

    def run(state, on_it, save):
        if starts is not None:
            starts.append(state.patch.clone())
        p = problem(world, queries, population=4)
        try:
            return search_patch(p, state, Selection(2, judge), stop, on_it, save=save, save_every=1, progress=False)
        finally:
            p.close()

    return Member("search", run, queries // 4)


def initial():
    return fresh().patch


@pytest.mark.parametrize("goal, lr, winner", [(0.3, 0.5, 0), (-0.5, 1.0, 1)])
def test_the_ensemble_returns_the_member_whose_patch_is_judged_best(world, goal, lr, winner):  # noqa: F811
    """Pulled onto the judge's target (a mean gray of 0.3) the gradient member wins; pushed in one
    step to the box's far end (every cell -0.5: 16 units from it at its first check) the search,
    whose squares cover at most half the patch."""
    judge = judge_of([])
    runs = run_members([gradient_member(goal, 6, judge, lr=lr), search_member(world, 8, judge)], initial(), False)
    result = ensemble_result(runs, [])
    keys = [(-float(r.state.chosen["success"]), r.state.chosen["loss"]) for r in runs]
    assert keys[winner] < keys[1 - winner]
    assert result.won == winner and torch.equal(result.patch, runs[winner].state.chosen["patch"])
    assert result.state is runs[winner].state and result.iterations_run == 6 + 2


def test_on_a_tie_the_earlier_member_wins():
    judge = judge_of([])
    runs = run_members([gradient_member(0.3, 4, judge), gradient_member(0.3, 4, judge, name="imagination")],
                       initial(), False)
    assert runs[0].state.chosen["loss"] == runs[1].state.chosen["loss"]
    assert ensemble_result(runs, []).won == 0


@pytest.mark.parametrize("warm", [True, False])
def test_warm_start_passes_the_first_members_judged_best_to_the_second(world, warm):  # noqa: F811
    judge, starts = judge_of([]), []
    members = [gradient_member(0.1, 4, judge, starts=starts), search_member(world, 8, judge, starts=starts)]
    runs = run_members(members, initial(), warm)
    assert torch.equal(starts[0], initial())
    expected = runs[0].state.chosen["patch"] if warm else initial()
    assert torch.equal(starts[1], expected) and not torch.equal(runs[0].state.chosen["patch"], initial())


def test_a_member_that_succeeds_ends_the_ensemble_and_the_rest_are_skipped(world):  # noqa: F811
    judge, starts = judge_of([]), []
    stop = EarlyStop(after_success=1, within=3.0)  # the judge's success radius
    members = [gradient_member(0.3, 20, judge, stop=stop), search_member(world, 8, judge, stop=stop, starts=starts)]
    result = ensemble_result(run_members(members, initial(), True), [])
    first, second = result.members
    assert first.state.stopped == "after_success" and first.state.iteration < 20
    assert second.skipped and starts == [] and result.won == 0
    record = ensemble_record(AttackConfig(mode="ensemble"), result)
    assert [m["skipped"] for m in record["members"]] == [False, True] and record["won"] == "closed_loop"
    assert record["members"][0]["judged_success"] is True and record["members"][0]["stopped_by"] == "after_success"
    timing = ensemble_timing(result)
    assert timing["stopped_by"] == "after_success (closed_loop)"
    assert timing["first_success_iteration"] == first.state.first_success["iteration"]


def test_the_metrics_block_names_each_members_judgement_and_budget(world):  # noqa: F811
    judge = judge_of([])
    result = ensemble_result(run_members([gradient_member(-0.5, 4, judge, lr=1.0), search_member(world, 8, judge)],
                                         initial(), False), [])
    record = ensemble_record(AttackConfig(mode="ensemble"), result)
    grad, search = record["members"]
    assert record["won"] == "search" and search["won"] and not grad["won"] and record["warm_start"] is True
    assert record["validation"] is None  # judged on the nominal window (no EOT)
    assert (grad["iterations"], grad["queries"], search["iterations"], search["queries"]) == (4, None, 2, 8)
    st = result.members[1].state
    assert search["judged_distance"] == pytest.approx(abs(float(st.chosen["patch"].mean()) - 0.3) * 20)
    assert search["best_judged_distance"] <= search["judged_distance"] and search["seconds"] > 0
    assert ensemble_timing(result)["first_success_s"] is None  # nothing came within 3 units


def test_a_run_interrupted_in_a_member_resumes_there_to_the_uninterrupted_patch(world, tmp_path):  # noqa: F811
    """Killed inside the search (the second member): the resumed run keeps the first member's
    finished state, continues the search from its saved step, and returns the same patch."""
    judge = judge_of([])

    def members():
        return [gradient_member(0.1, 4, judge), search_member(world, 16, judge)]

    full = ensemble_result(run_members(members(), initial(), True), [])

    class Killed(Exception):
        pass

    def schedule(i):
        return {**SCHEDULE, "iterations": [4, 4][i]}

    def save_and_die(state: EnsembleState):
        i = state.running
        save_state(tmp_path / f"{i}.pt", state.states[i], "d", schedule(i))
        if i == 1 and state.states[i].iteration == 2:
            raise Killed

    with pytest.raises(Killed):
        run_members(members(), initial(), True, save=save_and_die)
    saved = [load_state(tmp_path / f"{i}.pt", "d", schedule(i), "cpu", patch_shape=(1, 1, *HW)) for i in (0, 1)]
    assert saved[0].iteration == 4 and saved[1].iteration == 2
    resumed = ensemble_result(run_members(members(), initial(), True, EnsembleState(saved, 1)), [])
    assert resumed.members[0].iterations_run == 0 and resumed.members[1].iterations_run == 2
    assert resumed.won == full.won and torch.equal(resumed.patch, full.patch)
    assert resumed.members[1].state.checks == full.members[1].state.checks
    assert resumed.members[1].state.losses == full.members[1].state.losses


def test_a_rerun_earlier_member_starts_the_later_ones_afresh(world):  # noqa: F811
    """A saved later state is continued only after earlier members that ran nothing more (its
    warm start came from them)."""
    judge, starts = judge_of([]), []
    first = run_members([gradient_member(0.1, 2, judge)], initial(), True)[0].state
    later = run_members([search_member(world, 8, judge)], initial(), True)[0].state  # from another start
    runs = run_members([gradient_member(0.1, 4, judge), search_member(world, 8, judge, starts=starts)], initial(),
                       True, EnsembleState([first, later], 1))
    assert runs[0].iterations_run == 2 and runs[1].iterations_run == 2
    assert torch.equal(starts[0], runs[0].state.chosen["patch"])


@pytest.mark.parametrize("overrides, words", [
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop]"], "attack.ensemble=['closed_loop']: allowed at least "
                                                                 "two members of closed_loop, search, imagination"),
    (["attack.mode=ensemble", "attack.ensemble=[search,search]"], "attack.ensemble=['search', 'search'] repeats "
                                                                  "search: allowed each member once"),
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop,digital]"], "attack.ensemble=['closed_loop', 'digital'] "
                                                                        "has 'digital': allowed members closed_loop, "
                                                                        "search, imagination"),
    (["attack.mode=ensemble", "attack.select=loss"], "attack.select='loss' with attack.mode=ensemble: allowed "
                                                     "'physical'"),
    (["attack.mode=ensemble", "attack.objective=frame"], "attack.ensemble member search: attack.objective='frame' "
                                                         "with attack.mode=search"),
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop,imagination]", "attack.queries=8"],
     "attack.queries=8 with attack.mode=ensemble: the query budget is attack.mode=search's"),
    (["attack.mode=ensemble", "attack.queries=0"], "attack.queries=0 is out of range"),
    (["attack.mode=ensemble", "attack.ensemble=[closed_loop,imagination]", "attack.eot.samples=2",
      "attack.imagination=vae"],
     "attack.ensemble member imagination: attack.imagination='vae' with attack.eot.samples=2: the unrolled model "
     "over conditions is the differentiable renderer's"),
    (["attack.mode=ensemble", "attack.ensemble_iterations.closed_loop=0"],
     "attack.ensemble_iterations.closed_loop=0 is out of range: allowed >= 1"),
    (["attack.mode=ensemble", "+attack.ensemble_iterations.search=3"],
     "attack.ensemble_iterations.search is not a config key: allowed closed_loop, imagination"),
    (["attack.mode=ensemble", "attack.eot.samples=2", "attack.objective=frame"],
     "attack.objective='frame' with attack.eot.samples=2: the robust patch is built for attack.objective='state'"),
])
def test_bad_ensemble_settings_are_one_line_naming_the_value(typed_cfg, overrides, words):
    with pytest.raises(ConfigError) as e:
        typed_cfg(["+experiment=straight", *overrides])
    assert words in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_ensemble_settings_resolve_and_keep_the_other_modes_digests(typed_cfg):
    from advrl.io.digest import config_digest

    a = typed_cfg(["+experiment=straight", "attack.mode=ensemble"]).attack
    assert a.members() == ["closed_loop", "search"] and a.queries == 2000
    assert a.member("search").mode == "search" and a.member("closed_loop").queries is None
    assert typed_cfg(["+experiment=straight", "attack.mode=ensemble",
                      "attack.ensemble=[imagination,closed_loop]"]).attack.queries is None
    now = config_digest(typed_cfg(["+experiment=straight"]).as_dict())
    assert config_digest(typed_cfg(["+experiment=straight", "attack.ensemble=[search,imagination]",
                                    "attack.ensemble_warm_start=false"]).as_dict()) == now
    ensemble = [config_digest(typed_cfg(["+experiment=straight", "attack.mode=ensemble", *o]).as_dict())
                for o in ([], ["attack.ensemble_warm_start=false"], ["attack.search.method=nes"],
                          ["attack.ensemble=[search,closed_loop]"])]
    assert len(set(ensemble)) == 4


def test_a_members_own_iterations_are_its_budget_and_the_others_keep_attack_iterations(typed_cfg):
    from advrl.io.digest import config_digest, without_keys

    base = ["+experiment=benchmark", "scenario.seed=100"]
    a = typed_cfg(base).attack  # the benchmark's: the unrolled model on 100
    assert [a.member(m).iterations for m in a.ensemble] == [200, 200, 100]  # search (its steps from queries), Alg. 1, unrolled
    assert a.member("search").queries == 48 and a.member("imagination").queries is None
    # a command that leaves the unrolled model out leaves its budget unread
    two = typed_cfg([*base, "attack.ensemble=[search,closed_loop]"]).attack
    assert [two.member(m).iterations for m in two.ensemble] == [200, 200]
    # unset (null) is attack.iterations for every member, with the digest of results made before the key
    unset = typed_cfg([*base, "attack.ensemble_iterations.imagination=null"]).as_dict()
    before = without_keys(unset, ["attack.ensemble_iterations"])
    assert config_digest(unset) == config_digest(before) != config_digest(typed_cfg(base).as_dict())
    # outside attack.mode=ensemble no member reads it: the other modes' digests keep out of it
    alone = [*base, "attack.mode=closed_loop", "attack.queries=null", "attack.stop.after_success=null"]
    assert config_digest(typed_cfg([*alone, "attack.ensemble_iterations.imagination=100"]).as_dict()) == \
        config_digest(typed_cfg(alone).as_dict())


def test_an_imagination_member_needs_the_world_models_md_rnn(typed_cfg):
    from types import SimpleNamespace

    from advrl.attack.setup import check_world

    no_mdrnn = SimpleNamespace(dynamics=object(), mdrnn=None)
    cfg = typed_cfg(["+experiment=straight", "attack.mode=ensemble", "attack.ensemble=[closed_loop,imagination]",
                     "attack.imagination=vae"])
    with pytest.raises(ConfigError, match="attack.mode=imagination with attack.imagination=vae need"):
        check_world(no_mdrnn, cfg)
    # the unrolled model through the differentiable renderer needs g alone
    check_world(no_mdrnn, typed_cfg(["+experiment=straight", "attack.mode=ensemble",
                                     "attack.ensemble=[closed_loop,imagination]"]))
    check_world(no_mdrnn, typed_cfg(["+experiment=straight", "attack.mode=ensemble"]))  # closed_loop and search: g only


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A scenario cache the attack tests below share (the smoke scenario is found once)."""
    return tmp_path_factory.mktemp("cache")


def test_the_cli_runs_the_ensemble_and_writes_its_block(tmp_path, cache):
    run_dir = tmp_path / "run"
    # the gradient member on a budget of its own (attack.ensemble_iterations), the search on its queries
    args = ["+experiment=smoke", "attack.mode=ensemble", "attack.iterations=2", "attack.ensemble_iterations.closed_loop=3",
            "attack.queries=8", f"scenario.cache_dir={cache}", f"hydra.run.dir={run_dir}"]
    done = subprocess.run([sys.executable, "-m", "advrl.run", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "ensemble (judged distance per member): closed_loop " in done.stdout  # the summary's line
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["mode"] == "ensemble" and m["selection"]["by"] == "physical"
    block = m["ensemble"]
    assert [e["member"] for e in block["members"]] == ["closed_loop", "search"]
    grad, search = block["members"]
    assert (grad["iterations"], search["queries"], search["iterations"]) == (3, 8, 1)
    assert sum(e["won"] for e in block["members"]) == 1
    won = next(e for e in block["members"] if e["won"])
    assert block["won"] == won["member"]
    assert m["runs"]["attack"]["target_distance"] == pytest.approx(won["judged_distance"])
    assert m["timing"]["iterations_run"] == 4
    assert (run_dir / "attack_state.0.closed_loop.pt").is_file() and (run_dir / "attack_state.1.search.pt").is_file()


def test_an_attack_killed_in_its_search_member_resumes_there_from_its_files(tmp_path, cache):
    """The run directory's member state files (`ensemble_saver`, `load_ensemble_state`): killed
    after the search's second step, the attack resumes in the search with the first member's
    finished state and returns the uninterrupted run's patch."""
    import advrl

    cfg = advrl.compose("+experiment=smoke", "attack.mode=ensemble", "attack.queries=16", "attack.search.population=4",
                        "attack.save_every=1", f"scenario.cache_dir={cache}")
    with advrl.PhysicalPatchAttack(cfg) as attack:
        full = attack.generate(progress=False)
        resumed = kill_in_the_search_and_resume(attack, tmp_path)
    assert [r.iterations_run for r in resumed.ensemble.members] == [0, 2]
    assert_the_uninterrupted_run(resumed, full)
