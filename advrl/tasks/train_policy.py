"""task=train_policy: train our policy (expert -> behaviour cloning + DAgger -> A2C fine-tune).

    python -m advrl.run task=train_policy env.renderer=gymnasium     # reproduces the shipped policy

Writes policy_a2c.pt + policy_a2c.json (manifest) and summary.json in the run directory, with
TensorBoard logs under it. `policy.train.*` holds every hyper-parameter
(advrl/policy/config.py); `policy.train.bc=false policy.train.a2c_init=scratch` is A2C from
scratch. Resume an interrupted run by re-running it with `hydra.run.dir=<that run> resume=true`: BC is
reused from bc_policy.pt when it is there, A2C continues from a2c_checkpoints/last.ckpt (Lightning's
`ckpt_path`; the running episodes cannot be checkpointed, so the resumed run starts new ones).
The `trainer` group (conf/trainer/default.yaml: progress bar, logging frequency, gradient clip,
deterministic) goes to the BC rounds' and A2C's Lightning Trainers.
"""

from __future__ import annotations

from pathlib import Path

from advrl.config.schema import Config, ConfigError


def run(cfg: Config, run_dir: Path) -> dict:
    from advrl.policy.train import train_policy

    if cfg.policy.name != "a2c":
        raise ConfigError(f"task=train_policy trains our policy: policy={cfg.policy.name!r} is not trainable here "
                          f"(use policy=a2c)")
    summary = train_policy(cfg.policy.train, run_dir, resume=cfg.resume, trainer_kwargs=cfg.trainer.kwargs())
    ev = summary.get("evaluation") or {}
    print(f"trained policy -> {summary['checkpoint']} ({summary['train_seconds'] / 60:.1f} min); "
          f"mean return {ev.get('mean', float('nan')):.1f} on {len(ev.get('returns', []))} seeds")
    return summary
