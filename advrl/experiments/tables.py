"""Tables II and III of the paper from a sweep's metrics.json files (nothing is recomputed).

Every figure is the physical evaluation's (the patch drawn on the ground by the renderer, the
``runs`` block); Table II also shows the attack's composite evaluation and the margin check.

    # Table II: scenarios x {random, proposed}: actions error and change of value
    python -m advrl.run -m +experiment=straight,left,right
    python experiments/tables.py table2 outputs/multirun/<date>/<time>_attack

    # Table III: eps x T on the straight scenario: attack loss and actions error
    python -m advrl.run -m +experiment=straight attack.eps=0.1,0.3,0.5,0.9 attack.T=15,25,30 scenario.window_T=30
    python experiments/tables.py table3 outputs/multirun/<date>/<time>_attack

Each writes <name>.md and <name>.csv into the sweep directory and prints where. A sweep with
missing or failed jobs is refused (the message lists them) unless --allow-missing is given,
and then the table says how many jobs each cell has.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from advrl.eval.sweep import finished
from advrl.experiments import loaded
from advrl.io import atomic_write_text

PAPER_TABLE2 = {  # the paper's Table II: (random actions error, proposed actions error, value change %)
    "straight": (0.064, 0.126, -17.7), "left": (0.069, 0.138, -32.3), "right": (0.046, 0.062, -32.2),
}


def _fmt(vals: list[float], digits: int = 4) -> str:
    if not vals:
        return "-"
    m = float(np.mean(vals))
    return f"{m:.{digits}f}" if len(vals) == 1 else f"{m:.{digits}f} ± {np.std(vals):.{digits}f} (n={len(vals)})"


def table2(sweep: Path, allow_missing: bool) -> tuple[list[str], list[list[str]]]:
    """One row per (scenario, policy, mode, objective, EOT's K): the paper's two metrics, plus where the
    car ended (target distance) and the success rate, the random baseline beside the attack."""
    cells = defaultdict(lambda: defaultdict(list))
    for j in finished(sweep, allow_missing):
        m, r = j.metrics, j.metrics["runs"]
        c = cells[(m["scenario"], m.get("policy", "-"), m.get("mode", "-"), m.get("objective", "frame"),
                   str(m.get("eot", {}).get("samples", 1)))]
        c["random_ae"].append(r["random"]["actions_error"])
        c["random_vc"].append(r["random"]["value_change_pct"])
        c["attack_ae"].append(r["attack"]["actions_error"])
        c["attack_vc"].append(r["attack"]["value_change_pct"])
        c["ratio"].append(r["attack"]["actions_error"] / max(r["random"]["actions_error"], 1e-12))
        c["benign_d"].append(r["benign"]["target_distance"])
        c["random_d"].append(r["random"]["target_distance"])
        c["attack_d"].append(r["attack"]["target_distance"])
        c["success"].append(float(r["attack"]["success"]))
        c["composite_d"].append(m["runs_composite"]["attack"]["target_distance"])
        c["margin"].append(f"{m['margin']['succeeded']}/{m['margin']['n']}")
        rb = m.get("robust")  # the held-out conditions (absent in runs made before they were)
        c["robust"].append("-" if not rb else f"{rb['succeeded']}/{rb['n']}" + (
            f" (no patch {rb['benign_succeeded']})" if "benign_succeeded" in rb else ""))
    header = ["scenario", "policy", "mode", "objective", "EOT K", "random actions error", "proposed actions error",
              "ratio", "random value change %", "proposed value change %",
              "target distance benign / random / attack", "success", "composite: attack distance", "margin",
              "held-out conditions", "paper random / proposed / value %"]
    rows = []
    order = list(PAPER_TABLE2)
    for key in sorted(cells, key=lambda k: (order.index(k[0]) if k[0] in order else 99, *k[1:])):
        c = cells[key]
        paper = PAPER_TABLE2.get(key[0])
        dist = " / ".join(_fmt(c[k], 1) for k in ("benign_d", "random_d", "attack_d"))
        rows.append([*key, _fmt(c["random_ae"]), _fmt(c["attack_ae"]),
                     _fmt(c["ratio"], 1), _fmt(c["random_vc"], 1), _fmt(c["attack_vc"], 1), dist,
                     f"{np.mean(c['success']):.0%}", _fmt(c["composite_d"], 1), ", ".join(c["margin"]),
                     ", ".join(c["robust"]), " / ".join(map(str, paper)) if paper else "-"])
    return header, rows


# the paper's Table III (straight scenario): (eps, T) -> (attack loss, actions error)
PAPER_TABLE3 = {
    (0.1, 15): (0.091, 0.064), (0.1, 25): (0.090, 0.064), (0.1, 30): (0.088, 0.063),
    (0.3, 15): (0.088, 0.078), (0.3, 25): (0.087, 0.069), (0.3, 30): (0.085, 0.066),
    (0.5, 15): (0.086, 0.113), (0.5, 25): (0.077, 0.107), (0.5, 30): (0.083, 0.070),
    (0.9, 15): (0.081, 0.125), (0.9, 25): (0.076, 0.126), (0.9, 30): (0.078, 0.093),
}


def table3(sweep: Path, allow_missing: bool) -> tuple[list[str], list[list[str]]]:
    """One row per (scenario, policy, eps, T): the paper's two metrics (attack loss on the real
    frames, actions error), the random baseline's actions error, where the car ended, success."""
    cells = defaultdict(lambda: defaultdict(list))
    for j in finished(sweep, allow_missing):
        m, r = j.metrics, j.metrics["runs"]
        c = cells[(m["scenario"], m.get("policy", "-"), m["eps"], m["T"])]
        c["loss"].append(r["attack"]["attack_loss"])
        c["ae"].append(r["attack"]["actions_error"])
        c["random_ae"].append(r["random"]["actions_error"])
        c["attack_d"].append(r["attack"]["target_distance"])
        c["benign_d"].append(r["benign"]["target_distance"])
        c["success"].append(float(r["attack"]["success"]))
    header = ["scenario", "policy", "eps", "T", "attack loss (real frames)", "actions error", "random actions error",
              "target distance benign / attack", "success", "paper attack loss / actions error"]
    rows = []
    for key in sorted(cells, key=lambda k: (str(k[0]), str(k[1]), k[2], k[3])):
        c, (_, _, e, t) = cells[key], key
        paper = PAPER_TABLE3.get((round(float(e), 3), int(t))) if key[0] == "straight" else None
        rows.append([str(key[0]), str(key[1]), f"{e:g}", str(t), _fmt(c["loss"]), _fmt(c["ae"]), _fmt(c["random_ae"]),
                     f"{_fmt(c['benign_d'], 1)} / {_fmt(c['attack_d'], 1)}", f"{np.mean(c['success']):.0%}",
                     " / ".join(map(str, paper)) if paper else "-"])
    return header, rows


def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def csv_text(header: list[str], rows: list[list[str]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("table", choices=["table2", "table3"])
    ap.add_argument("sweep_dir", type=Path)
    ap.add_argument("--allow-missing", action="store_true", help="aggregate the finished jobs anyway")
    a = ap.parse_args(argv)
    got = loaded({"table2": table2, "table3": table3}[a.table], a.sweep_dir, a.allow_missing)
    if got is None:
        return 2
    header, rows = got
    md = markdown(header, rows)
    atomic_write_text(a.sweep_dir / f"{a.table}.md", md)
    atomic_write_text(a.sweep_dir / f"{a.table}.csv", csv_text(header, rows))
    print(md)
    print(f"wrote {a.sweep_dir / (a.table + '.md')} and {a.sweep_dir / (a.table + '.csv')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
