"""Command-line overrides checked before Hydra composes them.

Hydra takes a config group's override as the name of one of its options (``task=attack``); given a
number, a boolean, null or a list (``task=0``, ``env=true``, ``task=[]``) it fails deep in its
defaults list with an error that names neither the group nor the options, or silently selects
none. `check_group_overrides` turns each such override into a one-line `ConfigError` naming it
and the options, for the CLI (`advrl.run.cli`), the library (`advrl.compose`) and the tests alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from advrl.config.checks import ConfigError

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def group_options(group: str, conf_dir: Path = CONF_DIR) -> list[str] | None:
    """The option names of config group `group` (``task``, ``hydra/launcher``) under `conf_dir`,
    or None when `group` is no group there."""
    where = conf_dir / group
    if not where.is_dir():
        return None
    return sorted(p.stem for p in where.glob("*.yaml"))


def check_group_overrides(overrides: Sequence[str], conf_dir: Path = CONF_DIR) -> None:
    """Raise `ConfigError` for an override of a config group whose value is not an option's name
    (each value of a sweep's choices included). Overrides Hydra cannot parse are left to Hydra,
    which names them."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import ChoiceSweep, Glob
    from hydra.errors import HydraException

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except HydraException:
        return
    for o in parsed:
        options = group_options(o.key_or_group, conf_dir)
        if options is None or o.is_delete():
            continue
        value = o.value()
        if isinstance(value, Glob):
            continue
        values = value.list if isinstance(value, ChoiceSweep) else [value]
        if all(isinstance(v, str) and v for v in values):
            continue
        text = o.input_line or f"{o.get_key_element()}={o.get_value_string()}"
        extra = " (or a Hydra plugin's)" if o.key_or_group.startswith("hydra/") else ""
        raise ConfigError(f"{text} is not allowed: {o.key_or_group} is a config group, choose one of "
                          f"{', '.join(options)}{extra}")
