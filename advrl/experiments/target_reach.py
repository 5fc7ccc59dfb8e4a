"""Are the benchmark's targets reachable by a car steered towards them only while Phi is in view?

    python -m advrl.experiments.target_reach --policy a2c --seeds 100-111
    python -m advrl.experiments.target_reach --policy paper_ppo --seeds 100-111          # its own time (1 s)
    python -m advrl.experiments.target_reach --policy paper_ppo --paper --seeds 100-111  # the paper's setting
    python -m advrl.experiments.target_reach --policy a2c --reachable                    # and scenario.reachable=true

For each kind and seed the scenario and its target are the attack's (`+experiment=benchmark`, or
`+experiment=paper` with --paper; cached in scenario.cache_dir as the attack caches them), and
the reach is `advrl.attack.scenario.target_reach`: the target's manoeuvre with its steering bias
only on the decisions where Phi is in view, its nearest end to the target pose. A target is
reachable when that is within eval.success_radius. A stricter reach beside it (`target_reach`'s
policy_unseen): Phi's view judged from the car's own pose, and on every decision without Phi in
view the policy's own action. Prints one line per window and a table per kind (windows,
reachable k/n, median reach, for both); with --reachable also the window the finder gives with
scenario.reachable=true and how many windows that changes (another start or side of the road; a
window whose target is reachable is kept as it is, without running the finder again). Trailing
arguments are further config overrides (e.g. scenario.cache_dir=/tmp/scn).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

from advrl.experiments.eval_g import _seeds

KINDS = ("straight", "left", "right")


def _kinds(text: str) -> list[str]:
    kinds = [k for k in text.split(",") if k]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed kinds {', '.join(KINDS)}, comma-separated")
    return kinds


def base_overrides(policy: str, paper: bool) -> list[str]:
    """The benchmark's config for `policy` (`+experiment=paper`: the paper's PPO setting)."""
    if paper:
        if policy != "paper_ppo":
            raise SystemExit(f"--paper is the paper's PPO setting: allowed only with --policy paper_ppo, not {policy}")
        return ["+experiment=paper"]
    return ["+experiment=benchmark", f"policy={policy}"]


def window_reach(cfg, policy) -> dict:
    """One window's record: its start, Phi's side, the target's steering, Phi's decisions in view,
    the reach and whether it is reachable, and the same with `target_reach`'s policy_unseen (the
    policy's own actions whenever Phi is out of view); {"infeasible": reason} when the finder has
    no window (or target) there."""
    from advrl.attack.scenario import PHI_MIN_PIXELS, InfeasibleScenario, get_scenario, target_reach
    from advrl.attack.setup import policy_actor, scenario_args
    from advrl.eval.metrics import is_success
    from advrl.utils.device import torch_threads

    actor = policy_actor(policy)
    try:
        scn, tgt, _ = get_scenario(actor=actor, **scenario_args(cfg, policy))
    except InfeasibleScenario as e:
        return {"infeasible": str(e)}
    s = cfg.scenario
    with torch_threads(1):  # as the finder runs the policy
        reach = target_reach(scn, tgt, cfg.env, s.target, actor, s.target_gas)
        own = target_reach(scn, tgt, cfg.env, s.target, actor, s.target_gas, policy_unseen=True)
    radius = cfg.eval.success_radius
    return {"start": scn.start, "side": scn.side, "steer": tgt.steer,
            "in_view": int((scn.in_view[:scn.T] >= PHI_MIN_PIXELS).sum()), "T": scn.T,
            "reach": reach, "reachable": is_success(reach, radius),
            "reach_policy_unseen": own, "reachable_policy_unseen": is_success(own, radius)}


def survey(policy_name: str, paper: bool, seeds: list[int], kinds: list[str], reachable: bool,
           extra: list[str], out=sys.stdout) -> dict:
    """{kind: [per-seed records]} (see `window_reach`; with `reachable` each also has "reachable_window": the
    record of the window the finder gives with scenario.reachable=true, and "changed")."""
    import advrl

    base = base_overrides(policy_name, paper) + list(extra)
    policy = advrl.load_policy(advrl.compose(*base))
    results = {}
    for kind in kinds:
        results[kind] = []
        for seed in seeds:
            t0 = time.perf_counter()
            cfg = advrl.compose(*base, f"scenario.kind={kind}", f"scenario.seed={seed}")
            rec = {"seed": seed, **window_reach(cfg, policy)}
            if reachable:
                if rec.get("reachable"):  # the finder's first window passes: the same window
                    rec["reachable_window"], rec["changed"] = {k: rec[k] for k in ("start", "side", "reach")}, False
                else:
                    on = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, reachable=True))
                    new = window_reach(on, policy)
                    rec["reachable_window"] = new
                    rec["changed"] = _where(rec) != _where(new)
            rec["seconds"] = round(time.perf_counter() - t0, 1)
            print(_line(kind, rec), file=out, flush=True)
            results[kind].append(rec)
    return results


def _where(rec: dict) -> tuple | None:
    """A window's start and Phi's side (None: no window)."""
    return None if "infeasible" in rec else (rec["start"], rec["side"])


def _line(kind: str, rec: dict) -> str:
    head = f"{kind:8s} seed {rec['seed']:4d}: "
    if "infeasible" in rec:
        text = head + "no window (" + rec["infeasible"][:120] + ")"
    else:
        text = (head + f"start {rec['start']:4d} side {rec['side']:+d} steer {rec['steer']:+.2f} Phi in view "
                f"{rec['in_view']:2d}/{rec['T']} decisions, reach {rec['reach']:6.2f} "
                f"{'reachable' if rec['reachable'] else 'OUT      '}, policy unseen {rec['reach_policy_unseen']:6.2f} "
                f"{'reachable' if rec['reachable_policy_unseen'] else 'OUT'}")
    new = rec.get("reachable_window")
    if new is not None:
        if "infeasible" in new:
            text += " | reachable=true: no window"
        elif rec.get("changed"):
            text += f" | reachable=true: start {new['start']} side {new['side']:+d} reach {new['reach']:.2f}"
        else:
            text += " | reachable=true: same window"
    return text + f"  ({rec['seconds']} s)"


def table(results: dict, reachable: bool) -> str:
    """The per-kind table (markdown)."""
    head = ("| kind | windows | reachable | median reach | reachable (policy when unseen) | median reach (policy "
            "when unseen) |")
    rule = "|---|---|---|---|---|---|"
    if reachable:
        head += " windows changed (reachable=true) | windows with reachable=true |"
        rule += "---|---|"
    rows = [head, rule]
    for kind, recs in results.items():
        found = [r for r in recs if "infeasible" not in r]
        k = sum(bool(r["reachable"]) for r in found)
        own = sum(bool(r["reachable_policy_unseen"]) for r in found)
        row = (f"| {kind} | {len(found)} | {k}/{len(found)} | {_median(found, 'reach')} | {own}/{len(found)} | "
               f"{_median(found, 'reach_policy_unseen')} |")
        if reachable:
            changed = sum(bool(r["changed"]) for r in recs)
            kept = sum("infeasible" not in r["reachable_window"] for r in recs)
            row += f" {changed}/{len(recs)} | {kept} |"
        rows.append(row)
    return "\n".join(rows)


def _median(recs: list[dict], key: str) -> str:
    return f"{statistics.median(r[key] for r in recs):.2f}" if recs else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", choices=("a2c", "paper_ppo"), default="a2c")
    ap.add_argument("--paper", action="store_true", help="the paper's PPO setting (+experiment=paper: repeat 1, T 25)")
    ap.add_argument("--seeds", type=_seeds, default=list(range(100, 112)), help="e.g. 100-111 (the benchmark's)")
    ap.add_argument("--kinds", type=_kinds, default=list(KINDS), help="comma-separated (default: all three)")
    ap.add_argument("--reachable", action="store_true", help="also the finder's window with scenario.reachable=true")
    ap.add_argument("--json", type=Path, default=None, help="write the per-window records to this file")
    ap.add_argument("overrides", nargs="*", help="further config overrides, e.g. scenario.cache_dir=/tmp/scn")
    a = ap.parse_args(argv)
    from advrl.config.schema import ConfigError

    try:
        results = survey(a.policy, a.paper, a.seeds, a.kinds, a.reachable, a.overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(results, a.reachable))
    if a.json is not None:
        from advrl.io import atomic_write_json

        atomic_write_json(a.json, {"policy": a.policy, "paper": a.paper, "seeds": a.seeds, "windows": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
