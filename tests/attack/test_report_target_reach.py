"""metrics.json's scenario_detail.target_reach: the target's manoeuvre replayed once per attack
setup, however many times its metrics are written."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from advrl.attack import report
from advrl.attack.report import attack_metrics


def metrics_parts(cfg):
    """A setup's, a state's and an evaluation's parts `attack_metrics` reads."""
    scn = SimpleNamespace(kind="straight", T=cfg.attack.T, start=40, phi=np.zeros((4, 2)), side=1, heading_change=0.0,
                          meta={}, benign_poses=np.ones((cfg.attack.T + 1, 3)))
    setup = SimpleNamespace(cfg=cfg, scenario=scn, target=SimpleNamespace(pose=np.zeros(3), steer=0.5, off_road_at=3),
                            policy_path="p", policy=object())
    state = SimpleNamespace(best_loss=1.0, checks=[], chosen=None, best_iteration=0, backtracks=[])
    ev = SimpleNamespace(runs={"attack": {"attack_loss": 0.1}}, runs_composite={}, margin={}, robust=None, fidelity={},
                         seconds=0.0)
    return setup, state, ev


def test_the_target_reach_is_computed_once_per_setup(typed_cfg, monkeypatch):
    replays = []

    def target_reach(scn, tgt, env, style, actor, gas):
        replays.append(scn)
        return 2.5

    monkeypatch.setattr(report, "target_reach", target_reach)
    monkeypatch.setattr(report, "policy_actor", lambda policy: None)
    cfg = typed_cfg(["+experiment=straight"])
    setup, state, ev = metrics_parts(cfg)
    plan = SimpleNamespace(lr=0.1, selection=None)
    first = attack_metrics(setup, plan, state, ev, 0, {}, "d", {})
    second = attack_metrics(setup, plan, state, ev, 0, {}, "d", {})
    assert len(replays) == 1, "two metrics writes, one replay of the target's manoeuvre"
    for m in (first, second):
        assert m["scenario_detail"]["target_reach"] == 2.5
        assert m["scenario_detail"]["target_reachable"] is (2.5 <= cfg.eval.success_radius)
    other, _, _ = metrics_parts(cfg)  # another setup: its own target's reach
    attack_metrics(other, plan, state, ev, 0, {}, "d", {})
    assert len(replays) == 2
