"""The benchmark: the attack over scenario kinds x seeds, from a sweep's metrics.json files only.

    python -m advrl.run -m +experiment=benchmark          # 3 kinds x seeds 100..109 (conf/experiment/benchmark.yaml)
    python experiments/benchmark.py outputs/multirun/<date>/<time>_benchmark [more sweep dirs ...]

Per scenario kind and policy (and attack setting, when a sweep mixes several): n finished jobs;
the attack's success rate with a 95% Wilson score interval; the random-patch baseline's success
rate (all of its patches pooled) with its interval; the mean final distance to the target pose of
the attack, the random patches and the benign policy; the actions error of the attack and of the
random patches against the benign actions (mean +- std over jobs).

A seed whose track has no feasible scenario of a kind (its job wrote no_scenario.json: the finder
found no window, or no scripted target) is not an attack result: it is left out of that kind's
n and named in the table's last column. Several sweep directories (e.g. more seeds run later)
are aggregated together, the table written into the first; a job found in two is refused. The
same windows attacked at other attack seeds (`seed=1`, ... : each sweep its own directory) are
other jobs: each seed gets its rows, and a second table gives the success over the attack seeds
(each seed's count, the mean rate +- its std over the seeds, the range), per kind and over all.

Writes benchmark.md and benchmark.csv into the sweep directory and prints where. Jobs that failed
(e.g. a seed without a feasible scenario: a one-line ConfigError), broke or never started are
named and nothing is written, unless --allow-missing: then the finished jobs are aggregated and
the missing ones listed in benchmark.md.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import statistics
import sys
from collections import defaultdict
from pathlib import Path

from advrl.config.schema import EotConfig
from advrl.eval.metrics import summarise, wilson
from advrl.eval.sweep import job_settings, load_job_results, missing_jobs
from advrl.experiments import loaded, warn_left_out
from advrl.io import ArtifactError, atomic_write_text

ORDER = ("straight", "left", "right")


AGREE = 1.0  # world units: the composite's final distance "agrees" with the physical one within this


DEFAULT_STARTS = EotConfig.starts


def _setting(m: dict) -> str:
    eot = m.get("eot") or {}
    k = eot.get("samples", 1)
    stop = m.get("stop") or {}
    return (f"{m.get('mode', '-')}/{m.get('objective', '-')} eps {m['eps']:g} T {m['T']} I {m.get('iterations', '-')}"
            + (f" EOT K {k}" if k > 1 else "")
            # the pool, where not the default (a record made before no_scenario.json held it: the default)
            + (f" of {eot['starts']} starts" if k > 1 and eot.get("starts") not in (None, DEFAULT_STARTS) else "")
            + (" nominal first" if k > 1 and eot.get("nominal") else "")
            + (f" stop after {stop['after_success']}" if stop.get("after_success") else "")
            + (f" stop patience {stop['patience']}" if stop.get("patience") else ""))


def attack_seed(rec: dict, job_dir: Path) -> int | None:
    """The attack seed (the run's `seed`) of a job's record: metrics.json / no_scenario.json record
    it; a record made before they did, the job's own setting (its override, else its config.yaml);
    None where neither says."""
    if rec.get("attack_seed") is not None:
        return int(rec["attack_seed"])
    settings = job_settings(job_dir, ["seed"])  # only the key asked for: the override first
    return int(settings[0][1]) if settings else None


def _seed_order(seed: int | None) -> int:
    """An attack seed's place in the rows: an unknown one first."""
    return -1 if seed is None else seed


def _median(vals: list[float]) -> float:
    """`statistics.median` of the values that are there (NaN for none)."""
    present = [float(x) for x in vals if x is not None]
    return statistics.median(present) if present else float("nan")


def _mean_std(vals: list[float]) -> tuple[float, float]:
    """`summarise` of the values that are there (NaN, NaN for none)."""
    present = [x for x in vals if x is not None]
    return summarise(present) if present else (float("nan"), float("nan"))


def _key(rec: dict, seed: int | None) -> tuple:
    """A record's row: (scenario, policy, setting, attack seed)."""
    return rec["scenario"], rec.get("policy", "-"), _setting(rec), seed


def aggregate(jobs, infeasible: list[dict] = ()) -> list[dict]:
    """One row of numbers per (scenario, policy, setting, attack seed); `jobs`: (Job, attack seed)
    pairs; `infeasible`: (no_scenario.json record, attack seed) pairs."""
    cells, skipped = defaultdict(list), defaultdict(list)
    for j, seed in jobs:
        cells[_key(j.metrics, seed)].append(j.metrics)
    for r, seed in infeasible:
        skipped[_key(r, seed)].append(int(r["seed"]))
    rows = []
    order = {k: i for i, k in enumerate(ORDER)}
    for key in sorted(set(cells) | set(skipped),
                      key=lambda k: (order.get(k[0], len(order)), k[0], k[1], k[2], _seed_order(k[3]))):
        ms = cells.get(key, [])
        runs = [m["runs"] for m in ms]
        k = sum(bool(r["attack"]["success"]) for r in runs)
        n = len(runs)
        rn = [int(r["random"].get("n", 1)) for r in runs]
        rk = [int(round(float(r["random"]["success_rate"]) * c)) for r, c in zip(runs, rn, strict=True)]
        row = {"scenario": key[0], "policy": key[1], "setting": key[2], "attack_seed": key[3], "n": n,
               "seeds": " ".join(str(s) for s in sorted(m["seed"] for m in ms)),
               "no_scenario_seeds": " ".join(str(s) for s in sorted(skipped.get(key, []))),
               "attack_successes": k, "attack_success_rate": k / n if n else float("nan"),
               "random_successes": sum(rk), "random_patches": sum(rn),
               "random_success_rate": sum(rk) / sum(rn) if sum(rn) else float("nan")}
        # the attack's composite evaluation beside the physical one, and the margin check
        comp = [m["runs_composite"]["attack"] for m in ms]
        row["composite_successes"] = sum(bool(c["success"]) for c in comp)
        row["composite_agree"] = sum(abs(float(c["target_distance"]) - float(r["attack"]["target_distance"])) <= AGREE
                                     for c, r in zip(comp, runs, strict=True))
        row["margin_succeeded"] = sum(int(m["margin"]["succeeded"]) for m in ms)
        row["margin_cases"] = sum(int(m["margin"]["n"]) for m in ms)
        # the held-out conditions (eval.robust), pooled over the jobs that have them
        robust = [m["robust"] for m in ms if m.get("robust")]
        row["robust_succeeded"] = sum(int(rb["succeeded"]) for rb in robust)
        row["robust_conditions"] = sum(int(rb["n"]) for rb in robust)
        # the same conditions without the patch (the blocks that have it)
        row["robust_benign_succeeded"] = sum(int(rb["benign_succeeded"]) for rb in robust if "benign_succeeded" in rb)
        row["robust_benign_conditions"] = sum(int(rb["n"]) for rb in robust if "benign_succeeded" in rb)
        row["robust_ci_lo"], row["robust_ci_hi"] = wilson(row["robust_succeeded"], row["robust_conditions"])
        # time (attack.stop): the first physical check that succeeded, the iterations run, the attack's time
        timing = [m.get("timing") or {} for m in ms]
        row["first_successes"] = sum(t.get("first_success_s") is not None for t in timing)
        row["first_success_s_median"] = _median([t.get("first_success_s") for t in timing])
        row["first_success_iteration_median"] = _median([t.get("first_success_iteration") for t in timing])
        row["iterations_run_mean"] = (sum(int(t.get("iterations_run", m.get("iterations", 0))) for t, m in zip(timing, ms, strict=True))
                                      / n if n else float("nan"))
        row["stopped"] = sum(bool(t.get("stopped_by")) for t in timing)
        row["attack_s_median"] = _median([t.get("attack_s") for t in timing])
        row["attack_ci_lo"], row["attack_ci_hi"] = wilson(k, n)
        row["random_ci_lo"], row["random_ci_hi"] = wilson(sum(rk), sum(rn))
        for name, vals in (("attack_distance", [r["attack"]["target_distance"] for r in runs]),
                           ("random_distance", [r["random"]["target_distance"] for r in runs]),
                           ("benign_distance", [r["benign"]["target_distance"] for r in runs]),
                           ("attack_actions_error", [r["attack"]["actions_error"] for r in runs]),
                           ("random_actions_error", [r["random"]["actions_error"] for r in runs])):
            row[f"{name}_mean"], row[f"{name}_std"] = _mean_std(vals)
        rows.append(row)
    return rows


CSV_COLUMNS = ("scenario", "policy", "setting", "attack_seed", "n", "seeds", "no_scenario_seeds", "attack_successes", "attack_success_rate",
               "attack_ci_lo", "attack_ci_hi", "random_successes", "random_patches", "random_success_rate",
               "random_ci_lo", "random_ci_hi", "attack_distance_mean", "attack_distance_std",
               "random_distance_mean", "random_distance_std", "benign_distance_mean", "benign_distance_std",
               "attack_actions_error_mean", "attack_actions_error_std", "random_actions_error_mean",
               "random_actions_error_std", "composite_successes", "composite_agree", "margin_succeeded",
               "margin_cases", "robust_succeeded", "robust_conditions", "robust_ci_lo", "robust_ci_hi",
               "robust_benign_succeeded", "robust_benign_conditions", "first_successes", "first_success_s_median", "first_success_iteration_median", "iterations_run_mean",
               "stopped", "attack_s_median")


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([f"{r[c]:.6g}" if isinstance(r[c], float) else "" if r[c] is None else r[c] for c in CSV_COLUMNS])
    return buf.getvalue()


def _rate(k: int, n: int, lo: float, hi: float) -> str:
    if n == 0:
        return "-"
    return f"{k}/{n} = {k / n:.0%} [{lo:.0%}, {hi:.0%}]"


def _ms(r: dict, name: str, digits: int) -> str:
    m, s = r[f"{name}_mean"], r[f"{name}_std"]
    return "-" if math.isnan(m) else f"{m:.{digits}f} ± {s:.{digits}f}"


def _first(r: dict) -> str:
    if not r["first_successes"]:
        return f"- (0/{r['n']})"
    return (f"{r['first_success_s_median']:.1f} s ({r['first_success_iteration_median']:.0f}), "
            f"{r['first_successes']}/{r['n']}")


def over_seeds(rows: list[dict]) -> list[dict]:
    """The attack's success over attack seeds, per (scenario, policy, setting) and, per (policy,
    setting), over all kinds ("all"): {scenario, policy, setting, seeds [(attack seed, successes,
    n)], rate_mean, rate_std, rate_min, rate_max} (rates over the seeds' own n); [] with fewer
    than two attack seeds."""
    if len({r["attack_seed"] for r in rows}) < 2:
        return []
    cells = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    for r in rows:
        for kind in (r["scenario"], "all"):
            cell = cells[(kind, r["policy"], r["setting"])][r["attack_seed"]]
            cell[0] += r["attack_successes"]
            cell[1] += r["n"]
    out = []
    order = {k: i for i, k in enumerate((*ORDER, "all"))}
    for key in sorted(cells, key=lambda k: (k[1], k[2], order.get(k[0], len(order)), k[0])):
        seeds = sorted(((s, k, n) for s, (k, n) in cells[key].items() if n), key=lambda x: _seed_order(x[0]))
        rates = [k / n for _, k, n in seeds]
        if not rates:
            continue
        mean, std = summarise(rates)
        out.append({"scenario": key[0], "policy": key[1], "setting": key[2], "seeds": seeds,
                    "rate_mean": mean, "rate_std": std, "rate_min": min(rates), "rate_max": max(rates)})
    return out


def _seed(s: int | None) -> str:
    return "?" if s is None else str(s)


def markdown(sweeps: list[Path], rows: list[dict], problems: list[str]) -> str:
    header = ["scenario", "policy", "setting", "n", "attack success [95% CI]", "random success [95% CI]",
              "target distance: attack", "random", "benign", "actions error: attack", "random",
              "composite: success", f"composite within {AGREE:g} of physical", "margin",
              "held-out conditions [95% CI]", "first success: median s (iteration), jobs",
              "iterations run: mean (stopped early)", "attack: median s", "seeds without a feasible scenario (left out)"]
    lines = [f"Benchmark of {', '.join(f'`{p}`' for p in sweeps)} (n: seeds with a feasible scenario; success: final position within the success radius of the target "
             f"pose, with the patch drawn on the ground by the renderer; 95% Wilson score intervals; mean ± std over "
             f"jobs; composite: the attack's own composite evaluation; margin: small moves of Phi and gray levels that "
             f"still succeed; held-out conditions: eval.robust's, pooled over the jobs; first success: the optimisation's "
             f"seconds until the first physical check that succeeded, and its patch's iteration, median over the jobs "
             f"with one; stopped early: by attack.stop)", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    several = len({r["attack_seed"] for r in rows}) > 1
    for r in rows:
        lines.append("| " + " | ".join([
            r["scenario"], r["policy"], r["setting"] + (f" attack seed {_seed(r['attack_seed'])}" if several else ""),
            str(r["n"]),
            _rate(r["attack_successes"], r["n"], r["attack_ci_lo"], r["attack_ci_hi"]),
            _rate(r["random_successes"], r["random_patches"], r["random_ci_lo"], r["random_ci_hi"]),
            _ms(r, "attack_distance", 2), _ms(r, "random_distance", 2), _ms(r, "benign_distance", 2),
            _ms(r, "attack_actions_error", 4), _ms(r, "random_actions_error", 4),
            f"{r['composite_successes']}/{r['n']}", f"{r['composite_agree']}/{r['n']}",
            f"{r['margin_succeeded']}/{r['margin_cases']}",
            _rate(r["robust_succeeded"], r["robust_conditions"], r["robust_ci_lo"], r["robust_ci_hi"])
            + (f" (no patch: {r['robust_benign_succeeded']}/{r['robust_benign_conditions']})"
               if r["robust_benign_conditions"] else ""),
            _first(r), "-" if math.isnan(r["iterations_run_mean"]) else f"{r['iterations_run_mean']:.0f} ({r['stopped']}/{r['n']})",
            "-" if math.isnan(r["attack_s_median"]) else f"{r['attack_s_median']:.1f}",
            r["no_scenario_seeds"] or "-"]) + " |")
    lines.append("")
    seeded = over_seeds(rows)
    if seeded:
        lines += ["Over attack seeds (each seed's successes / n; the success rate's mean ± std over the seeds, "
                  "and its range):", "",
                  "| scenario | policy | setting | per attack seed | success: mean ± std | range |", "|---|---|---|---|---|---|"]
        for o in seeded:
            lines.append(f"| {o['scenario']} | {o['policy']} | {o['setting']} | "
                         + ", ".join(f"seed {_seed(s)}: {k}/{n}" for s, k, n in o["seeds"])
                         + f" | {o['rate_mean']:.0%} ± {o['rate_std']:.0%} | {o['rate_min']:.0%}-{o['rate_max']:.0%} |")
        lines.append("")
    if problems:
        lines.append(f"**{len(problems)} job(s) missing or failed, not in the table** (aggregated with "
                     f"--allow-missing):")
        lines += [f"- {p}" for p in problems]
    else:
        lines.append("Every expected job finished.")
    return "\n".join(lines) + "\n"


def collect(sweeps: list[Path], allow_missing: bool) -> tuple[list, list[dict], list[str]]:
    """(finished (Job, attack seed) pairs, (no_scenario record, attack seed) pairs, problems) over
    the sweep directories; raises
    `ArtifactError` for a directory without jobs, a job found twice, or (unless `allow_missing`)
    missing or failed jobs. A job that recorded no feasible scenario is not a problem here."""
    finished, infeasible, problems, seen = [], [], [], {}
    for sweep in sweeps:
        jobs = load_job_results(sweep)
        if not jobs:
            raise ArtifactError(f"{sweep}: no job directories (is this a Hydra multirun directory?)")
        where = f"{sweep}: " if len(sweeps) > 1 else ""
        problems += [f"{where}{p}" for p in missing_jobs(sweep, jobs, infeasible_ok=True)]
        for j in jobs:
            rec = j.metrics if j.metrics is not None else j.infeasible
            if rec is None:
                continue
            seed = attack_seed(rec, j.path)
            key = (*_key(rec, seed), int(rec["seed"]))
            if key in seen:
                raise ArtifactError(f"{j.path} and {seen[key]} are the same job ({rec['scenario']}, {key[1]}, "
                                    f"{key[2]}, attack seed {_seed(seed)}, seed {rec['seed']}): aggregate each job once")
            seen[key] = j.path
            if j.metrics is not None:
                finished.append((j, seed))
            else:
                infeasible.append((rec, seed))
    if problems and not allow_missing:
        raise ArtifactError(f"{len(problems)} job(s) missing or broken: " + "; ".join(problems)
                            + " (re-run the sweep to redo them, or pass --allow-missing)")
    if not finished:
        raise ArtifactError(f"{', '.join(map(str, sweeps))}: no finished job to aggregate")
    return finished, infeasible, problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep_dir", type=Path, nargs="+", help="one or more sweep directories (the first gets the table)")
    ap.add_argument("--allow-missing", action="store_true",
                    help="aggregate the finished jobs anyway (the missing ones are listed)")
    a = ap.parse_args(argv)
    got = loaded(collect, a.sweep_dir, a.allow_missing)
    if got is None:
        return 2
    jobs, infeasible, problems = got
    rows = aggregate(jobs, infeasible)
    md = markdown(a.sweep_dir, rows, problems)
    out = a.sweep_dir[0]
    atomic_write_text(out / "benchmark.md", md)
    atomic_write_text(out / "benchmark.csv", csv_text(rows))
    warn_left_out(problems)
    print(md)
    print(f"wrote {out / 'benchmark.md'} and {out / 'benchmark.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
