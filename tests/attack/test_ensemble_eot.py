"""attack.mode=ensemble with EOT (attack.eot.samples > 1): every member builds the robust patch
(closed_loop, search, imagination through the unrolled model; attack.imagination=vae refused in
one line, as attack.mode=imagination with EOT refuses it); each member runs its own mode's EOT,
judged by the validation conditions as that mode's own EOT run is; the member with the best
validated patch is returned, the next member warm-started from it; a run killed in its second
member (the search, the imagination) resumes to the uninterrupted patch; the command line writes
the ensemble block."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

import advrl
from advrl.attack.ensemble import ensemble_record, start_state
from advrl.attack.patch_attack import PhysicalPatchAttack
from advrl.config.schema import ConfigError
from tests.attack.ensemble_resume import assert_the_uninterrupted_run, kill_in_the_search_and_resume
from tests.conftest import REPO

# K = 2 conditions, 2 training starts, 2 validation conditions checked every iteration (step);
# the search's 12 queries are 6 candidates of 2 conditions: 3 steps of 2
TINY_EOT = ["+experiment=smoke", "attack.iterations=2", "attack.queries=12", "attack.search.population=2",
            "attack.eot.samples=2", "attack.eot.starts=2", "attack.eot.validation=2", "attack.eot.validate_every=1",
            "attack.save_every=1"]


def test_an_eot_ensemble_of_the_robust_methods_is_accepted(typed_cfg):
    a = typed_cfg(["+experiment=straight", "attack.mode=ensemble", "attack.eot.samples=8"]).attack
    assert a.members() == ["closed_loop", "search"] and a.eot.samples == 8 and a.queries == 2000
    assert a.member("closed_loop").eot.samples == 8 and a.member("search").eot.samples == 8
    b = typed_cfg(["+experiment=straight", "attack.mode=ensemble", "attack.eot.samples=8",
                   "attack.ensemble=[search,closed_loop]"]).attack
    assert b.members() == ["search", "closed_loop"]


@pytest.mark.parametrize("members", [["closed_loop", "imagination"], ["imagination", "search"]])
def test_an_eot_ensemble_with_an_imagination_member_is_accepted(typed_cfg, members):
    a = typed_cfg(["+experiment=straight", "attack.mode=ensemble", f"attack.ensemble=[{','.join(members)}]",
                   "attack.eot.samples=8"]).attack
    assert a.members() == members and a.imagination == "render"
    imagination = a.member("imagination")
    assert (imagination.mode, imagination.eot.samples, imagination.select) == ("imagination", 8, "physical")


@pytest.mark.parametrize("members", ["[closed_loop,imagination]", "[imagination,search]"])
def test_an_eot_ensemble_with_a_vae_imagination_member_is_one_line_naming_it(typed_cfg, members):
    with pytest.raises(ConfigError) as e:
        typed_cfg(["+experiment=straight", "attack.mode=ensemble", f"attack.ensemble={members}", "attack.eot.samples=8",
                   "attack.imagination=vae"])
    msg = str(e.value)
    assert msg.endswith("attack.ensemble member imagination: attack.imagination='vae' with attack.eot.samples=8: the "
                        "unrolled model over conditions is the differentiable renderer's: allowed "
                        "attack.imagination='render'") and "\n" not in msg, msg


@pytest.mark.parametrize("override, words", [
    ("attack.exact_gradient=true", "attack.exact_gradient=True with attack.eot.samples=8: the robust patch is built "
                                   "for attack.exact_gradient=False only"),
    ("attack.queries=7", "attack.queries=7 with attack.eot.samples=8: allowed a multiple of 8"),
    ("attack.eot.workers=2", "attack.ensemble member search: attack.eot.workers=2 with attack.mode=search"),
])
def test_an_eot_ensemble_keeps_the_other_eot_checks(typed_cfg, override, words):
    with pytest.raises(ConfigError) as e:
        typed_cfg(["+experiment=straight", "attack.mode=ensemble", "attack.eot.samples=8", override])
    assert words in str(e.value) and "\n" not in str(e.value), str(e.value)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A scenario cache the attack tests below share (the smoke scenario is found once)."""
    return tmp_path_factory.mktemp("cache")


def eot_cfg(cache, *overrides):
    return advrl.compose(*TINY_EOT, f"scenario.cache_dir={cache}", *overrides)


def test_each_member_runs_its_modes_eot_and_the_best_validated_patch_is_returned(cache):
    """Without warm start each member is its own mode's EOT run bit for bit (the same training
    conditions, the same checks on the same validation conditions); the ensemble returns the
    member whose validated result is best by the recorded numbers, and
    those numbers are the validation judge's on the returned patch."""
    order = ["attack.mode=ensemble", "attack.ensemble=[search,closed_loop]", "attack.ensemble_warm_start=false"]
    with advrl.PhysicalPatchAttack(eot_cfg(cache, *order)) as attack:
        result = attack.generate(progress=False)
        assert len(attack.validation) == 2
        record = ensemble_record(attack.cfg.attack, result.ensemble)
        again = attack.plan.selection.judge(result.patch)  # the validation conditions' judge
    for i, mode in enumerate(["search", "closed_loop"]):
        budget = "attack.queries=12" if mode == "search" else "attack.queries=null"  # the query budget is the search's
        with advrl.PhysicalPatchAttack(eot_cfg(cache, f"attack.mode={mode}", budget)) as alone:
            own = alone.generate(progress=False).state
        member = result.ensemble.members[i].state
        assert member.checks == own.checks and member.losses == own.losses, mode
        assert torch.equal(member.chosen["patch"], own.chosen["patch"]), mode
    assert record["validation"] == 2
    keys = [(-m["judged_success"], m["judged_objective"]) for m in record["members"]]
    assert keys[0] != keys[1]  # not decided by the tie rule
    won = min(range(2), key=lambda i: keys[i])
    assert result.ensemble.won == won and record["members"][won]["won"] and not record["members"][1 - won]["won"]
    assert record["won"] == ["search", "closed_loop"][won]
    assert torch.equal(result.patch, result.ensemble.members[won].state.chosen["patch"])
    assert (again[0], again[1]) == (record["members"][won]["judged_objective"], record["members"][won]["judged_success"])
    assert again[2] == pytest.approx(record["members"][won]["judged_distance"])


@pytest.fixture(scope="module")
def warm(cache):
    """The default ensemble (closed_loop, then search warm-started) at K = 2, run once: (the attack,
    its result, the patch each member started from)."""
    starts, generate = [], PhysicalPatchAttack.generate

    def recording(self, state=None, *args, **kwargs):
        if self.cfg.attack.mode != "ensemble":  # a member's run (`member_attacks`' views)
            starts.append((self.cfg.attack.mode, state.patch.clone()))
        return generate(self, state, *args, **kwargs)

    with advrl.PhysicalPatchAttack(eot_cfg(cache, "attack.mode=ensemble")) as attack:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(PhysicalPatchAttack, "generate", recording)
            full = attack.generate(progress=False)
        yield attack, full, starts


def test_warm_start_carries_the_best_validated_patch_to_the_search(warm):
    attack, full, starts = warm
    first = full.ensemble.members[0].state
    assert [m for m, _ in starts] == ["closed_loop", "search"]
    assert torch.equal(starts[0][1], attack.fresh_state().patch)
    assert torch.equal(starts[1][1], first.chosen["patch"]) and not torch.equal(starts[1][1], starts[0][1])


def test_an_eot_ensemble_killed_in_its_search_resumes_to_the_uninterrupted_patch(warm, tmp_path):
    attack, full, _ = warm
    resumed = kill_in_the_search_and_resume(attack, tmp_path)
    assert [r.iterations_run for r in resumed.ensemble.members] == [0, 1]
    assert_the_uninterrupted_run(resumed, full)


@pytest.mark.slow  # the EOT members' mechanism is tested in process above; the K = 1 ensemble's CLI smoke is in the default run
def test_the_cli_runs_an_eot_ensemble_and_writes_its_block(tmp_path, cache):
    run_dir = tmp_path / "run"
    args = [*TINY_EOT, "attack.mode=ensemble", "attack.queries=4", "eval.robust.conditions=1",
            f"scenario.cache_dir={cache}", f"hydra.run.dir={run_dir}"]
    done = subprocess.run([sys.executable, "-m", "advrl.run", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert done.returncode == 0, done.stderr[-2000:]
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["mode"] == "ensemble" and m["eot"]["samples"] == 2 and m["selection"]["validation"] == 2
    block = m["ensemble"]
    assert block["validation"] == 2 and [e["member"] for e in block["members"]] == ["closed_loop", "search"]
    grad, search = block["members"]
    assert (grad["iterations"], search["queries"], search["iterations"]) == (2, 4, 1)
    assert all(0.0 <= e["judged_success"] <= 1.0 for e in block["members"])  # shares of the validation set
    won = next(e for e in block["members"] if e["won"])
    assert block["won"] == won["member"] and m["selection"]["judged_objective"] == won["judged_objective"]
    assert m["robust"]["n"] == 1  # the held-out evaluation of the returned patch, as in every mode


# --- an imagination member: the unrolled model over the conditions (advrl/attack/unrolled.py) ------
# no search member: no query budget; a coarser map than the default, built faster
IMAGINATION = ["attack.queries=null", "attack.view.texels_per_unit=2"]


@pytest.fixture(scope="module")
def imagined(cache):
    """The ensemble [closed_loop, imagination] at K = 2, warm-started, run once: (the attack, its
    result, the patch each member started from)."""
    starts, generate = [], PhysicalPatchAttack.generate

    def recording(self, state=None, *args, **kwargs):
        if self.cfg.attack.mode != "ensemble":  # a member's run (`member_attacks`' views)
            starts.append((self.cfg.attack.mode, state.patch.clone()))
        return generate(self, state, *args, **kwargs)

    with advrl.PhysicalPatchAttack(eot_cfg(cache, "attack.mode=ensemble", "attack.ensemble=[closed_loop,imagination]",
                                           *IMAGINATION)) as attack:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(PhysicalPatchAttack, "generate", recording)
            full = attack.generate(progress=False)
        yield attack, full, starts


def test_an_imagination_member_is_judged_on_the_validation_conditions_and_the_best_is_returned(imagined):
    """Both members' judged results are the validation judge's on their patches (a share of the 2
    conditions); the warm-started imagination member's first check is the closed loop's judged
    patch judged again, the same numbers; the returned patch is the best validated one."""
    attack, full, _ = imagined
    assert len(attack.validation) == 2
    record = ensemble_record(attack.cfg.attack, full.ensemble)
    assert record["validation"] == 2 and [m["member"] for m in record["members"]] == ["closed_loop", "imagination"]
    for entry, run in zip(record["members"], full.ensemble.members, strict=True):
        st = run.state
        assert not entry["skipped"] and entry["iterations"] == 2 and len(st.checks) == 2  # validate_every=1
        assert entry["judged_success"] in (0.0, 0.5, 1.0)  # a share of the 2 validation conditions
        objective, success, distance = attack.plan.selection.judge(st.chosen["patch"])
        assert (objective, success) == (entry["judged_objective"], entry["judged_success"])
        assert distance == pytest.approx(entry["judged_distance"])
    closed_loop, imagination = (r.state for r in full.ensemble.members)
    assert imagination.checks[0][1:] == [closed_loop.chosen["loss"], closed_loop.chosen["success"]]
    keys = [(-m["judged_success"], m["judged_objective"]) for m in record["members"]]
    assert keys[0] != keys[1]  # not decided by the tie rule
    won = min(range(2), key=lambda i: keys[i])
    assert full.ensemble.won == won and record["won"] == ["closed_loop", "imagination"][won]
    assert torch.equal(full.patch, full.ensemble.members[won].state.chosen["patch"])


def test_an_imagination_member_is_its_modes_eot_run_from_the_warm_start(imagined, cache):
    """The imagination member starts from the closed loop's best validated patch and is then
    attack.mode=imagination's EOT run (judged physically on the validation conditions) from that
    patch, bit for bit: the same training conditions' losses, the same checks, the same patch."""
    attack, full, starts = imagined
    closed_loop, member = (r.state for r in full.ensemble.members)
    assert [m for m, _ in starts] == ["closed_loop", "imagination"]
    assert torch.equal(starts[0][1], attack.fresh_state().patch)
    assert torch.equal(starts[1][1], closed_loop.chosen["patch"]) and not torch.equal(starts[1][1], starts[0][1])
    with advrl.PhysicalPatchAttack(eot_cfg(cache, "attack.mode=imagination", "attack.select=physical",
                                           *IMAGINATION)) as alone:
        own = alone.generate(start_state(closed_loop.chosen["patch"]), progress=False).state
    assert member.checks == own.checks and member.losses == own.losses
    assert torch.equal(member.chosen["patch"], own.chosen["patch"])


def test_an_eot_ensemble_killed_in_its_imagination_member_resumes_to_the_uninterrupted_patch(imagined, tmp_path):
    attack, full, _ = imagined
    resumed = kill_in_the_search_and_resume(attack, tmp_path, killed_at=1)  # the second member, here imagination
    assert [r.iterations_run for r in resumed.ensemble.members] == [0, 1]
    assert_the_uninterrupted_run(resumed, full)
