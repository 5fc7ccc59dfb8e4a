"""The paper's tables and figures from sweep outputs: `python -m advrl.experiments.<tables|fig3|fig4|benchmark> ...`
(or `python experiments/<script>.py` in a checkout). Each reads only the jobs' result files."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from advrl.io import ArtifactError


def figure_parser(doc: str, what: str, figure: str) -> argparse.ArgumentParser:
    """A figure script's arguments: the run or sweep directory, --out, --allow-missing."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path", type=Path, help=f"{what} or a sweep of them")
    ap.add_argument("--out", type=Path, default=None,
                    help=f"the figure's PNG, its PDF beside it (default: <path>/{figure})")
    ap.add_argument("--allow-missing", action="store_true", help="plot the finished jobs anyway")
    return ap


def figure_out(a: argparse.Namespace, figure: str) -> Path | None:
    """The figure's PNG path (--out, or <path>/`figure`; its PDF goes beside it), or None once
    an --out not ending in .png is printed as one line (the script exits 2)."""
    out = a.out or a.path / figure
    if out.suffix.lower() != ".png":
        print(f"experiments: error: --out {str(out)!r}: must end in .png (the PDF is written beside it, "
              f"as {out.with_suffix('.pdf').name})", file=sys.stderr)
        return None
    return out


def loaded(load, *args):
    """`load(*args)`, or None once its `ArtifactError` is printed as one line (the script exits 2)."""
    try:
        return load(*args)
    except ArtifactError as e:
        print(f"experiments: error: {e}", file=sys.stderr)
        return None


def warn_left_out(problems: list[str]) -> None:
    """One line per job left out of an aggregate (`--allow-missing`)."""
    for p in problems:
        print(f"experiments: warning: left out: {p}", file=sys.stderr)
