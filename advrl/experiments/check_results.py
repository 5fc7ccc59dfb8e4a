"""`make check-results`: re-run the headline commands at small budgets and compare their figures
with the ones docs/results.md publishes, within the tolerances it states.

    python experiments/check_results.py                 # every check (a few minutes on 2 cores)
    python experiments/check_results.py --only straight_I200 --out /tmp/checks

Long rollouts are chaotic in their last bits and those bits differ between CPUs (docs/determinism.md):
a figure made here is bit-identical on the machine that made it, not on another one. So each
check states a tolerance a figure may move by across machines, and the published value is the one
measured on the project's machine. The checks live in one table of docs/results.md (the section
"Headline checks"): one row a figure,

    | check | command | figure | published | tolerance |
    | straight_I200 | `+experiment=straight attack.iterations=200` | `metrics.json: runs.attack.success` | true | exact |

`command` is the advrl overrides of the run (one run a check, shared by its rows), `figure` the
result file and the dotted key in it (`returns.mean` style; a list's mean with `mean(...)`),
`published` the figure docs/results.md states, and `tolerance` ``exact`` (booleans, counts) or
``+-X`` (|measured - published| <= X). A check whose inputs are missing here (the paper's PPO file)
is skipped with the reason. Exit status: 0 when every figure is within its tolerance, 1 otherwise,
2 on bad input (the table unreadable, an unknown --only name).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
RESULTS_MD = REPO / "docs" / "results.md"
SECTION = "## Headline checks"


class CheckTableError(ValueError):
    """docs/results.md's check table is missing or malformed (one line naming the row)."""


@dataclass(frozen=True)
class Row:
    check: str        # the run's name; rows with the same name share one run
    command: str      # advrl overrides
    file: str         # the result file in the run directory
    key: str          # dotted key in it; "mean(a.b)" for a list's mean
    published: object  # bool, int or float
    tolerance: float | None  # None: exact

    def measured_in(self, result: dict):
        m = re.fullmatch(r"mean\((.+)\)", self.key)
        value = _lookup(result, m.group(1) if m else self.key, self)
        if m:
            if not isinstance(value, list) or not value:
                raise CheckTableError(f"{self.check}: {self.key}: {m.group(1)} is not a non-empty list")
            return sum(float(v) for v in value) / len(value)
        return value

    def within(self, measured) -> bool:
        if self.tolerance is None:  # a bool is no count: True must not pass for 1
            return isinstance(measured, bool) == isinstance(self.published, bool) and measured == self.published
        if isinstance(measured, bool) or not isinstance(measured, (int, float)) or not math.isfinite(measured):
            return False
        return abs(float(measured) - float(self.published)) <= self.tolerance


def _lookup(result: dict, dotted: str, row: Row):
    node = result
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise CheckTableError(f"{row.check}: {row.file} has no key {dotted!r} (at {part!r})")
        node = node[part]
    return node


def _value(text: str, where: str):
    t = text.strip()
    if t in ("true", "false"):
        return t == "true"
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        raise CheckTableError(f"{where}: published value {text!r} is not true, false or a number") from None


def _tolerance(text: str, where: str) -> float | None:
    t = text.strip().replace("±", "+-")
    if t == "exact":
        return None
    m = re.fullmatch(r"\+-\s*([0-9.]+)", t)
    if not m:
        raise CheckTableError(f"{where}: tolerance {text!r} must be 'exact' or '+-X'")
    return float(m.group(1))


def read_checks(path: Path = RESULTS_MD) -> list[Row]:
    """The rows of `path`'s "Headline checks" table."""
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise CheckTableError(f"{path}: cannot read it ({e.strerror})") from None
    try:
        start = next(i for i, line in enumerate(lines) if line.startswith(SECTION))
    except StopIteration:
        raise CheckTableError(f"{path}: no section {SECTION!r}") from None
    rows = []
    for n, line in enumerate(lines[start + 1:], start + 2):
        if line.startswith("## "):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else []
        if len(cells) != 5 or cells[0] in ("check", "") or set(cells[0]) <= set("-: "):
            continue
        where = f"{path.name}:{n}"
        check, command, figure, published, tolerance = cells
        fm = re.fullmatch(r"`?([\w.]+):\s*([\w.()]+)`?", figure)
        if not fm:
            raise CheckTableError(f"{where}: figure {figure!r} must be `file: key`")
        rows.append(Row(check=check, command=command.strip("`"), file=fm.group(1), key=fm.group(2),
                        published=_value(published, where), tolerance=_tolerance(tolerance, where)))
    if not rows:
        raise CheckTableError(f"{path}: the section {SECTION!r} has no check rows")
    for r in rows:
        same = {x.command for x in rows if x.check == r.check}
        if len(same) > 1:
            raise CheckTableError(f"{path}: check {r.check!r} has {len(same)} different commands")
    return rows


def skip_reason(command: str) -> str | None:
    """Why a check cannot run on this machine (None: it can): its policy's file is not here."""
    from advrl.api import compose

    cfg = compose(*shlex.split(command))
    path = cfg.policy.checkpoint_path()
    if path is not None and not Path(path).is_file():
        return f"policy={cfg.policy.name}: its file {path} is not here"
    return None


def run_check(command: str, run_dir: Path) -> tuple[int, float, str]:
    """Run `python -m advrl.run <command> hydra.run.dir=<run_dir>`: (exit status, seconds, last line)."""
    cmd = [sys.executable, "-m", "advrl.run", *shlex.split(command), f"hydra.run.dir={run_dir}"]
    env = {**os.environ, "SDL_VIDEODRIVER": os.environ.get("SDL_VIDEODRIVER", "dummy")}
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    (run_dir.parent / f"{run_dir.name}.log").write_text(p.stdout + p.stderr)
    last = ((p.stderr or p.stdout).strip().splitlines() or [""])[-1]
    return p.returncode, time.perf_counter() - t0, last


def main(argv: list[str] | None = None, runner=run_check) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", action="append", default=[], help="run only this check (repeatable)")
    ap.add_argument("--out", type=Path, default=None,
                    help="where the runs go (default outputs/check-results/<date>_<time>)")
    ap.add_argument("--results", type=Path, default=RESULTS_MD, help="the results file with the check table")
    args = ap.parse_args(argv)
    try:
        rows = read_checks(args.results)
    except CheckTableError as e:
        print(f"check-results: error: {e}", file=sys.stderr)
        return 2
    names = list(dict.fromkeys(r.check for r in rows))
    unknown = [n for n in args.only if n not in names]
    if unknown:
        print(f"check-results: error: --only {', '.join(unknown)}: no such check; allowed {', '.join(names)}",
              file=sys.stderr)
        return 2
    names = [n for n in names if not args.only or n in args.only]
    out = args.out or REPO / "outputs" / "check-results" / time.strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    failed, lines = 0, []
    for name in names:
        mine = [r for r in rows if r.check == name]
        command = mine[0].command
        why = skip_reason(command)
        if why:
            lines.append(f"{name}: skipped ({why})")
            continue
        print(f"[{name}] advrl {command}", flush=True)
        code, seconds, last = runner(command, out / name)
        if code != 0:
            failed += len(mine)
            lines.append(f"{name}: FAILED to run (exit {code}, {seconds:.0f} s): {last}")
            continue
        for r in mine:
            try:
                result = json.loads((out / name / r.file).read_text())
                measured = r.measured_in(result)
                ok = r.within(measured)
            except (OSError, ValueError) as e:
                measured, ok = f"unreadable ({e})", False
            failed += not ok
            tol = "exact" if r.tolerance is None else f"+-{r.tolerance:g}"
            shown = f"{measured:.4g}" if isinstance(measured, float) else str(measured)
            lines.append(f"{name}: {r.key} = {shown} (published {r.published}, {tol}) "
                         f"{'ok' if ok else 'OUT OF TOLERANCE'} [{seconds:.0f} s]")
    print("\n".join(lines))
    total = sum(len([r for r in rows if r.check == n]) for n in names)
    print(f"check-results: {total - failed} of {total} figures within tolerance ({out})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
