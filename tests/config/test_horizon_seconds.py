"""Time is physical, decisions are not: the attack's horizon (attack.horizon_s) and its start
conditions (attack.eot.start_shift_s, attack.eot.start_noise_s) are set in simulated seconds and
converted with the policy's action repeat; attack.T (and attack.eot.start_shift) stay explicit
overrides in decisions. Our agent at repeat 2 keeps its numbers and its digests."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from omegaconf import OmegaConf

from advrl.config.schema import Config, ConfigError, validate
from advrl.config.seconds import FPS, decisions, seconds_of
from advrl.io.digest import config_digest, without_keys

NEW_KEYS = ("attack.horizon_s", "attack.eot.start_shift_s", "attack.eot.start_noise_s")


def test_the_conversion_is_the_nearest_whole_decision_halves_up():
    from gymnasium.envs.box2d.car_racing import FPS as GYM_FPS

    from advrl.world_model.dynamics import FPS as DYNAMICS_FPS

    assert FPS == GYM_FPS == DYNAMICS_FPS == 50
    assert [decisions(1.0, r) for r in (1, 2, 8)] == [50, 25, 6]   # 6.25 -> 6
    assert decisions(0.3, 2) == 8 and decisions(0.4, 8) == 3       # 7.5 and 2.5: halves up
    assert decisions(0.04, 2) == 1 and decisions(0.04, 8) == 0     # 0.25 -> 0
    assert seconds_of(6, 8) == pytest.approx(0.96) and seconds_of(25, 2) == pytest.approx(1.0)


@pytest.mark.parametrize("overrides, T", [([], 25), (["env.action_repeat=1"], 50), (["policy=paper_ppo"], 6),
                                          (["attack.horizon_s=0.5"], 13), (["policy=paper_ppo", "attack.horizon_s=2"], 13),
                                          (["env.action_repeat=1", "attack.horizon_s=0.5"], 25)])
def test_the_horizon_in_seconds_gives_T_at_the_action_repeat(typed_cfg, overrides, T):
    cfg = typed_cfg(overrides)
    assert cfg.attack.T == T and cfg.attack.horizon_s is None  # the validated config holds the decisions


@pytest.mark.parametrize("overrides", [["attack.T=15"], ["policy=paper_ppo", "attack.T=15"],
                                       ["env.action_repeat=1", "attack.T=15"]])
def test_T_alone_stays_decisions_at_any_action_repeat(typed_cfg, overrides):
    assert typed_cfg(["+experiment=straight", *overrides]).attack.T == 15


def test_a_sweep_over_T_keeps_working_in_decisions(typed_cfg):
    """Table III: attack.T=15,25,30 with one start for every T (scenario.window_T=30)."""
    for T in (15, 25, 30):
        cfg = typed_cfg(["+experiment=straight", "attack.eps=0.5", f"attack.T={T}", "scenario.window_T=30"])
        assert (cfg.attack.T, cfg.scenario.window_T) == (T, 30)


@pytest.mark.parametrize("overrides, keys", [
    (["attack.T=10", "attack.horizon_s=0.5"], ("attack.T=10", "attack.horizon_s=0.5")),
    (["attack.eot.start_shift=2", "attack.eot.start_shift_s=0.1"],
     ("attack.eot.start_shift=2", "attack.eot.start_shift_s=0.1")),
])
def test_both_a_time_in_seconds_and_in_decisions_is_one_line_naming_both(compose_cfg, overrides, keys):
    with pytest.raises(ConfigError) as e:
        validate(compose_cfg(overrides))
    msg = str(e.value)
    assert "\n" not in msg and all(k in msg for k in keys) and "both given: allowed one of them" in msg, msg


@pytest.mark.parametrize("overrides, message", [
    (["policy=paper_ppo", "attack.horizon_s=0.05"],
     "attack.horizon_s=0.05 is 0 decisions at env.action_repeat=8 (0.16 s each): allowed horizon_s >= 0.08 s"),
    (["attack.horizon_s=30"], "attack.horizon_s=30 is 750 decisions at env.action_repeat=2 (0.04 s each): allowed "
                              "horizon_s < 20.02 s (at most 500 decisions)"),
    (["attack.horizon_s=0"], "attack.horizon_s=0.0 is out of range"),
    (["attack.eot.start_noise_s=-1"], "attack.eot.start_noise_s=-1.0 is out of range"),
])
def test_a_horizon_of_no_decision_is_refused_in_one_line(compose_cfg, overrides, message):
    with pytest.raises(ConfigError) as e:
        validate(compose_cfg(overrides))
    assert str(e.value).startswith(message) and "\n" not in str(e.value), str(e.value)


@pytest.mark.parametrize("overrides, shift, noise", [([], 1, 10), (["policy=paper_ppo"], 0, 3),
                                                     (["env.action_repeat=1"], 2, 20),
                                                     (["attack.eot.start_shift_s=0.1", "attack.eot.start_noise_s=0.2"], 3, 5),
                                                     (["attack.eot.start_shift=2"], 2, 10)])
def test_the_start_shift_and_noise_in_seconds_give_decisions(typed_cfg, overrides, shift, noise):
    from advrl.attack.robust import held_out_ranges

    cfg = typed_cfg(overrides)
    e, repeat = cfg.attack.eot, cfg.env.action_repeat
    assert (e.start_shift, e.start_shift_s, e.noise_decisions(repeat)) == (shift, None, noise)
    ranges = held_out_ranges(cfg)  # the robust block's: decisions and the seconds they last
    assert (ranges["start_shift"], ranges["start_noise_decisions"]) == (shift, noise)
    assert ranges["start_shift_s"] == pytest.approx(shift * repeat / 50)
    assert ranges["start_noise_s"] == pytest.approx(noise * repeat / 50)


@pytest.mark.parametrize("overrides, noisy", [([], 10), (["policy=paper_ppo"], 3)])
def test_a_start_gets_its_noise_over_start_noise_s(typed_cfg, monkeypatch, overrides, noisy):
    """`build_start` perturbs the steering and gas of the decisions within start_noise_s before the
    start: 10 at our agent's repeat 2 (as before), 3 (0.48 s) at the PPO's 8."""
    import advrl.attack.eot as E
    import advrl.envs.conditions as C

    cfg = typed_cfg(overrides)
    scn = SimpleNamespace(seed=0, start=40, start_actions=np.tile([[0.0, 0.5, 0.0]], (40, 1)),
                          benign_actions=np.tile([[0.0, 0.5, 0.0]], (5, 1)))
    seen = []

    def window(seed, actions, env):
        seen.append(np.asarray(actions))
        raise E.EpisodeEnded("stop here")

    monkeypatch.setattr(E, "EpisodeWindow", window)
    with pytest.raises(E.StartInfeasible):
        E.build_start(SimpleNamespace(scenario=scn, cfg=cfg), C.StartVariant(0, 3))
    changed = np.flatnonzero((seen[0] != scn.start_actions).any(axis=1))
    assert changed.min() == 40 - noisy and changed.max() == 39


def test_our_agent_keeps_T_25_and_its_digests(typed_cfg):
    """+experiment=straight: T 25 and a start shift of 1 decision as before, and the config digest
    of a result made before the seconds keys (without them, the start shift in decisions)."""
    cfg = typed_cfg(["+experiment=straight"])
    assert cfg.attack.T == 25 and cfg.attack.eot.start_shift == 1 and cfg.attack.eot.noise_decisions(2) == 10
    now = cfg.as_dict()
    before = without_keys(now, NEW_KEYS)
    assert before["attack"]["T"] == 25 and before["attack"]["eot"]["start_shift"] == 1
    assert config_digest(now) == config_digest(before)
    # the same job however it is written: the horizon in seconds, or T in decisions
    assert config_digest(typed_cfg(["+experiment=straight", "attack.horizon_s=1.0"]).as_dict()) == config_digest(now)
    assert config_digest(typed_cfg(["+experiment=straight", "attack.T=25"]).as_dict()) == config_digest(now)
    # the PPO's start noise spans other decisions than before: another digest than a result made then
    ppo = typed_cfg(["+experiment=straight", "policy=paper_ppo", "attack.T=25"]).as_dict()
    assert config_digest(ppo) != config_digest(without_keys(ppo, NEW_KEYS))
    assert config_digest(typed_cfg(["+experiment=straight", "attack.eot.start_noise_s=0.8"]).as_dict()) != \
        config_digest(now)


def test_the_validated_config_validates_again_to_itself(typed_cfg):
    """What save() writes as config.yaml (the validated config) and task=robustness reads back:
    the decisions it holds, not a horizon given twice."""
    for overrides in (["attack.horizon_s=0.5"], ["policy=paper_ppo"], ["attack.T=12"]):
        cfg = typed_cfg(overrides)
        again = validate(OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.structured(cfg)))
        assert again.as_dict() == cfg.as_dict()
        assert dataclasses.replace(cfg, seed=1).attack.T == cfg.attack.T


def test_a_setting_in_seconds_on_a_validated_config_replaces_its_decisions(typed_cfg):
    """PhysicalPatchAttack(cfg, horizon_s=...) on a config whose T was resolved: the seconds win."""
    from advrl.attack.patch_attack import with_settings

    cfg = typed_cfg(["+experiment=straight"])
    assert with_settings(cfg, {"horizon_s": 0.5}).attack.T == 13
    assert with_settings(cfg, {"T": 7}).attack.T == 7
    assert with_settings(cfg, {"attack": {"eot": {"start_shift_s": 0.2}}}).attack.eot.start_shift == 5
    with pytest.raises(ConfigError, match="both given"):
        with_settings(cfg, {"T": 7, "horizon_s": 0.5})


def test_metrics_record_the_horizon_in_seconds_and_decisions(typed_cfg, monkeypatch):
    from advrl.attack import report
    from advrl.attack.report import attack_metrics

    monkeypatch.setattr(report, "scenario_target_reach", lambda setup: 0.0)  # (its rollouts need a policy)
    cfg = typed_cfg(["+experiment=straight", "policy=paper_ppo"])
    scn = SimpleNamespace(kind="straight", T=cfg.attack.T, start=40, phi=np.zeros((4, 2)), side=1,
                          heading_change=0.0, meta={}, benign_poses=np.ones((cfg.attack.T + 1, 3)))
    tgt = SimpleNamespace(pose=np.zeros(3), steer=0.5, off_road_at=3)
    setup = SimpleNamespace(cfg=cfg, scenario=scn, target=tgt, policy_path="p")
    state = SimpleNamespace(best_loss=1.0, checks=[], chosen=None, best_iteration=0, backtracks=[])
    ev = SimpleNamespace(runs={"attack": {"attack_loss": 0.1}}, runs_composite={}, margin={}, robust=None,
                         fidelity={}, seconds=0.0)
    m = attack_metrics(setup, SimpleNamespace(lr=0.1, selection=None), state, ev, 0, {}, "d", {})
    assert (m["T"], m["action_repeat"]) == (6, 8) and m["horizon_s"] == pytest.approx(0.96)


def test_a_jobs_config_yaml_with_a_null_T_is_its_resolved_T(tmp_path):
    """A sweep job's config.yaml (the composed config) holds attack.T: null when the horizon was set
    in seconds: its result, which records the resolved T, is still its own."""
    from advrl.eval.sweep import not_this_jobs

    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"attack": {"T": None, "horizon_s": None, "eps": 0.9}}))
    assert not_this_jobs(tmp_path, "metrics.json", {"T": 25, "eps": 0.9}) is None
    assert "eps" in not_this_jobs(tmp_path, "metrics.json", {"T": 25, "eps": 0.5})
