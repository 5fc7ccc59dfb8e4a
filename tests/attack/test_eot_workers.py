"""attack.eot.workers: pass 1's simulators in worker processes give the attack's numbers bit for
bit; a worker's failure is one line naming it; the setting changes no digest."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import advrl
import advrl.attack.eot as E
import advrl.envs.conditions as C
from advrl.attack.closed_loop import simulate_conditions
from advrl.attack.eot_workers import SimulatorWorkers, WorkerError


@pytest.fixture(scope="module")
def eot_setup(tmp_path_factory):
    """The main command's setting with 3 conditions an iteration from a pool of 4 starts, and two
    simulator workers holding the same pool."""
    from advrl.attack.setup import build_attack
    from advrl.utils.device import torch_threads

    cfg = advrl.compose("+experiment=straight", "attack.eot.samples=3", "attack.eot.starts=4",
                        f"scenario.cache_dir={tmp_path_factory.mktemp('cache')}")
    with torch_threads(1):
        setup = build_attack(cfg, torch.device("cpu"))
        window = setup.window()
        starts = E.start_pool(setup, cfg.attack.eot.starts, cfg.seed)
    workers = SimulatorWorkers(cfg, [s.variant for s in starts], 2)
    yield cfg, setup, window, starts, workers
    workers.close()
    window.close()
    for s in starts:
        s.close()


def test_workers_give_the_attacks_loss_gradient_and_actions_bit_for_bit(eot_setup):
    from advrl.utils.device import torch_threads

    cfg, setup, window, starts, workers = eot_setup
    nominal = setup.problem(window)
    kw = dict(base=nominal, starts=starts, sampler=C.ConditionSampler(cfg.attack.eot), samples=3, seed=cfg.seed,
              phi0=setup.scenario.phi)
    here, there = E.EotProblem(**kw), E.EotProblem(**kw, workers=workers)
    patch = setup.initial_patch().requires_grad_(True)
    with torch_threads(1):
        for it in range(2):  # two iterations: other conditions, the workers' buffers reused
            loss0, rec0 = here.loss(patch, it)
            (g0,) = torch.autograd.grad(loss0, patch)
            loss1, rec1 = there.loss(patch, it)
            (g1,) = torch.autograd.grad(loss1, patch)
            assert torch.equal(loss0, loss1) and torch.equal(g0, g1)
            assert np.array_equal(rec0.actions, rec1.actions)
            assert g0.abs().sum() > 0
        runs = here.conditions(5, tuple(patch.shape[-2:]))
        a = simulate_conditions(nominal, patch.detach(), runs)
        b = workers.simulate(nominal, patch.detach(), runs, starts, setup.scenario.phi)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            if key == "actions":
                assert np.array_equal(x[key], y[key])
            elif not isinstance(x[key], torch.Tensor):  # where the episode ended: None, or the decision and why
                assert x[key] == y[key], key
            else:
                assert x[key].dtype == y[key].dtype and torch.equal(x[key], y[key]), key


def test_a_workers_error_is_one_line_naming_it_and_a_dead_worker_is_named(eot_setup):
    *_, workers = eot_setup
    with pytest.raises(WorkerError, match=r"^simulator worker 1: unknown request 'nonsense'$"):
        workers._ask({1: ("nonsense",)})
    # a step before any begin: the worker's own error, as one line
    with pytest.raises(WorkerError, match=r"^simulator worker 0: KeyError"):
        workers._ask({0: ("step", {7: np.zeros(3, np.float32)}, True)})


def test_a_dead_worker_is_named(eot_setup):
    cfg, _, _, starts, _ = eot_setup
    workers = SimulatorWorkers(cfg, [s.variant for s in starts[:1]], 2)
    try:
        workers._procs[1].kill()
        workers._procs[1].join()
        with pytest.raises(WorkerError, match=r"simulator worker 1 died"):
            workers._ask({1: ("end",)})
    finally:
        workers.close()


def test_fewer_than_two_workers_and_out_of_range_settings_are_refused(typed_cfg):
    from advrl.config.schema import ConfigError

    with pytest.raises(ValueError, match="workers >= 2"):
        SimulatorWorkers(None, [], 1)
    with pytest.raises(ConfigError, match=r"attack\.eot\.workers=0"):
        typed_cfg(["+experiment=straight", "attack.eot.workers=0"])


def test_the_number_of_workers_changes_no_digest(typed_cfg):
    from advrl.io.digest import config_digest

    one = typed_cfg(["+experiment=straight", "attack.eot.samples=4"])
    two = typed_cfg(["+experiment=straight", "attack.eot.samples=4", "attack.eot.workers=2"])
    other = typed_cfg(["+experiment=straight", "attack.eot.samples=3"])
    assert config_digest(one.as_dict()) == config_digest(two.as_dict())
    assert config_digest(one.as_dict()) != config_digest(other.as_dict())


def test_workers_start_inside_a_process_whose_start_method_a_child_does_not_know(eot_setup):
    """Inside a joblib (loky) sweep job the global start method is "loky", which a spawned child
    cannot set: the workers are started with "spawn" as the global method, then it is put back."""
    import multiprocessing as mp
    from multiprocessing import context

    cfg, _, _, starts, _ = eot_setup
    previous = mp.get_start_method(allow_none=True)
    class OnlyHere(type(mp.get_context("spawn"))):  # a start method no child knows
        _name = "only-here"

    context._concrete_contexts["only-here"] = OnlyHere()
    try:
        mp.set_start_method("only-here", force=True)
        with SimulatorWorkers(cfg, [s.variant for s in starts[:1]], 2) as workers:
            assert mp.get_start_method() == "only-here"
            assert workers._ask({0: ("end",), 1: ("end",)}) == {0: {}, 1: {}}  # both answer
    finally:
        mp.set_start_method(previous, force=True)
        del context._concrete_contexts["only-here"]
