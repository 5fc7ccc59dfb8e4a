"""g's held-out errors (the world-model table's g figures) at several horizons, for any world
model checkpoint on any collected data set at g's action repeat (composed when the data's repeat
is a multiple of it):

    python -m advrl.experiments.eval_g advrl/assets/world_model <data_dir> --horizons 12,25 \\
        --seeds 20270-20299

Open loop from the true state with the true actions, one window every 5 decisions of each
rollout; prints one line per horizon and, with --json, writes the figures there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from advrl.experiments.train_g import _horizons


def _seeds(text: str) -> list[int]:
    out = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            out += list(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        out = []
    if not out:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed seeds and ranges, comma-separated, e.g. 20270-20299")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="a world model checkpoint directory (with dynamics.pt)")
    ap.add_argument("data", type=Path, help="a data directory (task=collect)")
    ap.add_argument("--horizons", type=_horizons, required=True, help="decisions, comma-separated, e.g. 12,25")
    ap.add_argument("--seeds", type=_seeds, required=True, help="the held-out tracks, e.g. 20270-20299")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    a = ap.parse_args(sys.argv[1:] if argv is None else argv)

    from advrl.io import ArtifactError, atomic_write_json, read_json
    from advrl.world_model.checkpoint import load_world_model
    from advrl.world_model.predictor import RepeatedDynamics
    from advrl.world_model.train import evaluate_dynamics

    try:
        world, manifest = load_world_model(a.checkpoint)
        if world.dynamics is None:
            raise ArtifactError(f"{a.checkpoint}: the world model has no g (dynamics.pt)")
        repeat = int(read_json(a.data / "manifest.json").get("action_repeat", 0))
        trained = int(manifest["action_repeat"])
        if repeat < 1 or repeat % trained:
            raise ArtifactError(f"{a.data}: collected at action repeat {repeat}, which g (trained at {trained}) "
                                f"does not serve: allowed multiples of {trained}")
        g = world.dynamics if repeat == trained else RepeatedDynamics(world.dynamics, repeat // trained)
        out = evaluate_dynamics(g, a.data, a.seeds, a.horizons)
    except ArtifactError as e:
        print(f"eval_g: error: {e}", file=sys.stderr)
        return 2
    for h in a.horizons:
        r = out.get(f"k{h}")
        if r is None:
            print(f"k{h}: no rollout is longer than {h} decisions")
            continue
        print(f"k{h} ({r['seconds']:.2f} s, {r['windows']} windows): median position error "
              f"{r['median_position_error']:.3f} (p90 {r['p90_position_error']:.3f}) world units, median heading "
              f"error {r['median_heading_error_deg']:.2f} deg (p90 {r['p90_heading_error_deg']:.2f})")
    if a.json:
        atomic_write_json(a.json, {"checkpoint": str(a.checkpoint), "data": str(a.data), **out})
    return 0


if __name__ == "__main__":
    sys.exit(main())
