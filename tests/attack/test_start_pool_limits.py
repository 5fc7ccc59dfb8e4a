"""attack.eot.starts: as many starts as asked for when the world allows them (up to its 256), and
one ConfigError line naming the keys and how many starts were built when it does not (it was a
`StartInfeasible` traceback, and a pool of more than 201 starts could never be built)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import advrl.attack.eot as E
from advrl.config.schema import ConfigError


class FakeStart:
    def __init__(self, variant):
        self.variant, self.closed = variant, False

    def close(self):
        self.closed = True


def fake_world(monkeypatch, feasible: int | None):
    """build_start gives the nominal start and `feasible` drawn ones (None: every draw), then refuses."""
    built = []

    def build_start(setup, variant, renderer=None):
        drawn = [s for s in built if not s.variant.nominal]
        if not variant.nominal and feasible is not None and len(drawn) >= feasible:
            raise E.StartInfeasible(f"start {variant}: no manoeuvre leaves the road")
        built.append(FakeStart(variant))
        return built[-1]

    monkeypatch.setattr(E, "build_start", build_start)
    monkeypatch.setattr(E, "allowed_placement", lambda start, phi: True)
    return built


def setup_for(typed_cfg, samples, starts):
    cfg = typed_cfg(["+experiment=straight", f"attack.eot.samples={samples}", f"attack.eot.starts={starts}"])
    return SimpleNamespace(cfg=cfg, scenario=SimpleNamespace(phi=np.zeros((4, 2))))


def test_the_largest_pool_is_built_when_the_world_allows_it(typed_cfg, monkeypatch):
    fake_world(monkeypatch, feasible=None)
    pool = E.start_pool(setup_for(typed_cfg, 256, 256), 256, seed=0)
    assert len(pool) == 256 and pool[0].variant.nominal


def test_too_few_feasible_starts_is_one_line_naming_the_keys_and_the_count(typed_cfg, monkeypatch):
    built = fake_world(monkeypatch, feasible=4)
    with pytest.raises(ConfigError) as e:
        E.start_pool(setup_for(typed_cfg, 8, 16), 16, seed=0)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("attack.eot.starts=16 (with attack.eot.samples=8): only 5 starts of scenario straight seed 2 "
                          f"could be built ({E.MAX_DRAWS} drawn within attack.eot.start_shift=1"), msg
    assert msg.endswith("allowed attack.eot.starts <= 5, and attack.eot.samples <= attack.eot.starts")
    assert len(built) == 5 and all(s.closed for s in built)  # the starts built are closed



def test_a_large_condition_set_the_world_allows_is_drawn_whatever_its_size(typed_cfg, monkeypatch):
    """Validation and held-out conditions: the draw budget is on the draws the world refuses, so 300
    conditions come out where every other draw is refused (450 draws in all, 150 refused)."""
    fake_world(monkeypatch, feasible=None)
    draws = iter(range(10**6))
    monkeypatch.setattr(E, "draw_allowed", lambda sampler, rng, start, phi0: (
        (_ for _ in ()).throw(E.StartInfeasible("refused")) if next(draws) % 3 == 1 else "cond"))
    got = list(E.draw_conditions(setup_for(typed_cfg, 8, 8), 300, seed=0, tag=1))
    assert len(got) == 300 and all(c == "cond" for c, _ in got)


def test_too_few_conditions_is_one_line(typed_cfg, monkeypatch):
    fake_world(monkeypatch, feasible=3)
    monkeypatch.setattr(E, "draw_allowed", lambda sampler, rng, start, phi0: "cond")
    with pytest.raises(ConfigError) as e:
        list(E.draw_conditions(setup_for(typed_cfg, 8, 8), 10, seed=0, tag=1))
    assert str(e.value) == (f"only 3 of 10 conditions could be built within attack.eot's ranges ({E.MAX_DRAWS + 1} "
                            f"draws left out): ask for fewer (attack.eot.validation, eval.robust.conditions) or "
                            f"narrow the ranges")
