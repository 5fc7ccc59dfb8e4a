"""Train g alone (the car dynamics) at the config's action repeat, with the shipped VAE and no
MD-RNN: the world model of an action repeat no MD-RNN was trained at, for the closed-loop state
objective. The paper's own setting (its PPO at repeat 1, `+experiment=paper`) uses it:

    advrl task=collect policy=paper_ppo env.action_repeat=1 world_model=paper_r1
    python -m advrl.experiments.train_g --out <dir> --horizons 25,50 \\
        policy=paper_ppo env.action_repeat=1 world_model=paper_r1

The overrides are the CLI's (`world_model.data_dir` is the data read, `world_model.dynamics.*`
g's training, `world_model.data.val_seeds` the held-out tracks). Writes ``<dir>/world_model``
(dynamics.pt, vae.pt, manifest.json with the command, the data and the held-out errors at each
horizon), ``<dir>/train_dynamics.json`` and the training's logs; prints the errors.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path


def _horizons(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed whole numbers of decisions >= 1, comma-separated")
    return values


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="the training's directory")
    ap.add_argument("--horizons", type=_horizons, default=None,
                    help="held-out open-loop horizons in decisions, comma-separated, e.g. 25,50 "
                         "(default: world_model.eval.dynamics_horizon)")
    ap.add_argument("--vae-from", type=Path, default=None,
                    help="the checkpoint whose VAE is shipped beside g (default: the shipped world model)")
    ap.add_argument("--resume", action="store_true", help="continue an interrupted training in --out")
    ap.add_argument("overrides", nargs="*", help="config overrides, as on the advrl command line")
    a = ap.parse_args(argv)

    import advrl
    from advrl.config.checks import ConfigError
    from advrl.config.schema import WORLD_MODEL_ASSET
    from advrl.io import ArtifactError
    from advrl.world_model.train import train_dynamics

    try:
        cfg = advrl.compose(*a.overrides)
        wm = cfg.world_model_settings()
        result = train_dynamics(wm, cfg.world_model.data_dir, a.out, a.vae_from or WORLD_MODEL_ASSET,
                                horizons=a.horizons, resume=a.resume, trainer_kwargs=cfg.trainer.kwargs(),
                                command="python -m advrl.experiments.train_g " + shlex.join(argv))
    except (ConfigError, ArtifactError) as e:
        print(f"train_g: error: {e}", file=sys.stderr)
        return 2
    for key, g in result["metrics"].get("dynamics_horizons", {}).items():
        if isinstance(g, dict):
            print(f"g {key} ({g['seconds']:.2f} s, {g['windows']} windows): median position error "
                  f"{g['median_position_error']:.3f} (p90 {g['p90_position_error']:.3f}) world units, median "
                  f"heading error {g['median_heading_error_deg']:.2f} deg (p90 {g['p90_heading_error_deg']:.2f})")
    print(f"world model -> {result['checkpoint']} ({result['seconds'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
