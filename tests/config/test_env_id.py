"""env.id names the env every task builds: advrl's CarRacing is the only one, so any other id is
refused in one line naming it and the allowed one (it used to be accepted and ignored)."""

from __future__ import annotations

import pytest

from advrl.config.schema import ConfigError
from advrl.envs import ENV_ID


@pytest.mark.parametrize("env_id", ["CarRacing-v3", "advrl/CarRacing-v1", "LunarLander-v3"])
def test_another_env_id_is_refused_naming_the_allowed_one(typed_cfg, env_id):
    with pytest.raises(ConfigError) as e:
        typed_cfg([f"env.id={env_id}"])
    msg = str(e.value)
    assert msg.startswith(f"env.id={env_id!r} is not allowed: allowed {ENV_ID}") and "\n" not in msg, msg


def test_the_default_id_is_the_env_the_tasks_build(typed_cfg):
    from advrl.envs.wrappers import make_agent_env

    cfg = typed_cfg([f"env.id={ENV_ID}"])
    env = make_agent_env(cfg.env.action_repeat, cfg.env.renderer, cfg.env.frame_stack, cfg.env.max_episode_steps)
    try:
        assert env.unwrapped.spec.id == cfg.env.id == ENV_ID
    finally:
        env.close()


def test_the_cli_refuses_it_in_one_line(tmp_path):
    from tests.reliability.helpers import run_cli

    p = run_cli(["task=rollout", "env.id=CarRacing-v3", f"hydra.run.dir={tmp_path / 'run'}"])
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert lines[-1] == (f"advrl: error: env.id='CarRacing-v3' is not allowed: allowed {ENV_ID} (the only env advrl "
                         f"builds; to lay a patch in another CarRacing env, wrap it in "
                         f"advrl.envs.wrappers.GroundPatch)"), p.stderr
    assert "Traceback" not in p.stderr
