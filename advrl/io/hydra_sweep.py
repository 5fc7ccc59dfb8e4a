"""A Hydra multirun sweep directory's own record: what its `multirun.yaml` says was swept.

What the sweep readers (`advrl.eval.sweep`) and the TensorBoard run names of a sweep's jobs
(`advrl.utils.tensorboard.sweep_run_name`) both read.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from advrl.io.atomic import ArtifactError


def read_yaml(path: Path):
    """A YAML file's contents; `ArtifactError` naming it when it is not UTF-8 or not YAML."""
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as e:
        raise ArtifactError(f"{path}: not a readable YAML file ({type(e).__name__}: "
                            f"{(str(e).splitlines() or [''])[0][:160]})") from None


def sweep_grid(sweep_dir: str | Path) -> dict[str, list[str]]:
    """{key: [values]} of everything the sweep swept, expanded as Hydra's basic sweeper does.

    It reads `hydra.sweeper.params` (e.g. a `+experiment` file's `scenario.seed: range(100,112)`) and the command line, and
    expands every sweep with Hydra's override parser (`range()`, `choice()`, quoted values).
    A later single-valued override of a swept key (the command line after the params) ends
    that key's sweep, as in Hydra.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    f = Path(sweep_dir) / "multirun.yaml"
    if not f.is_file():
        return {}
    doc = read_yaml(f)
    try:
        hcfg = (doc or {}).get("hydra") or {}
        params = ((hcfg.get("sweeper") or {}).get("params") or {})
        task = (hcfg.get("overrides") or {}).get("task", []) or []
        if not isinstance(params, dict) or not isinstance(task, list):
            raise TypeError
    except (AttributeError, TypeError):
        raise ArtifactError(f"{f}: not a Hydra multirun.yaml (hydra.sweeper.params must be a mapping and "
                            f"hydra.overrides.task a list)") from None
    parser = OverridesParser.create()
    grid: dict[str, list[str]] = {}
    for ov in [f"{k}={v}" for k, v in params.items()] + list(task):
        try:
            o = parser.parse_override(ov)
        except Exception as e:  # a sweep Hydra itself could not have run
            raise ArtifactError(f"{f}: cannot parse the sweep override {ov!r} ({str(e).splitlines()[0]})") from None
        key = o.key_or_group if o.package is None else f"{o.key_or_group}@{o.package}"
        if o.is_sweep_override() and o.is_discrete_sweep():
            grid[key] = list(o.sweep_string_iterator())
        else:
            grid.pop(key, None)
    return grid
