"""How advrl is installed, and what follows from it: the checkout it runs from (if any), the
command that adds an optional extra, where the paper's PPO file is looked for.

advrl runs either from a source checkout (``pip install -e .``, or the checkout on PYTHONPATH:
the package directory's parent holds advrl's pyproject.toml) or from an installed wheel (the
package in a site-packages, no checkout). Paths relative to the package mean something only in
the first case: in the second they point inside the environment advrl is installed in.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
from pathlib import Path

from advrl.config.checks import ConfigError

PACKAGE_DIR = Path(__file__).resolve().parents[1]
PROJECT_NAME = re.compile(r'^name\s*=\s*"advrl"\s*$', re.MULTILINE)  # pyproject.toml's [project] name
PAPER_PPO_FILE = "ppo_carracing_xtma.pkl"
PAPER_PPO_ENV = "ADVRL_PAPER_PPO"
# The optional launchers: the Hydra launcher config that needs a plugin -> (its module, what to
# install, the extra that installs it).
LAUNCHER_PLUGINS = {
    "submitit_slurm": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher", "slurm"),
    "submitit_local": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher", "slurm"),
}


def checkout_root(package_dir: Path | None = None) -> Path | None:
    """The source checkout advrl runs from (the directory holding its pyproject.toml), or None
    when it runs from an installed wheel. `package_dir`: the advrl package's directory (None: this one)."""
    root = (package_dir or PACKAGE_DIR).parent
    try:
        text = (root / "pyproject.toml").read_text()
    except (OSError, UnicodeDecodeError):
        return None
    return root if PROJECT_NAME.search(text) else None


def install_hint(extra: str, package_dir: Path | None = None) -> str:
    """The command that installs `extra` into this install: ``pip install -e '.[extra]'`` in the
    checkout advrl runs from, else ``pip install 'advrl[extra]'`` (pip takes the installed advrl
    and adds the extra's packages)."""
    root = checkout_root(package_dir)
    if root is None:
        return f"pip install {shlex.quote(f'advrl[{extra}]')}"
    command = f"pip install -e {shlex.quote(f'.[{extra}]')}"
    try:
        here = Path.cwd().resolve() == root.resolve()
    except OSError:  # the working directory was removed
        here = False
    return command if here else f"{command} in the checkout {root}"


def plugin_installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package that is missing, or a module set to None
        return False


def missing_launcher_line(choice: str, missing_config: str) -> str | None:
    """One line for a launcher config (`hydra/launcher=<choice>`) that failed to compose because
    `missing_config` (``hydra/launcher/<name>``, the plugin's own config) is not there, its
    plugin not being installed; None when that is not why."""
    group, _, name = missing_config.rpartition("/")
    if group != "hydra/launcher" or name not in LAUNCHER_PLUGINS:
        return None
    module, dist, extra = LAUNCHER_PLUGINS[name]
    if plugin_installed(module):
        return None
    return (f"hydra/launcher={choice} needs {dist} (the {extra} extra), which is not installed: "
            f"{install_hint(extra)}")


# --- the paper's PPO ---------------------------------------------------------------------------
def paper_ppo_places(package_dir: Path | None = None) -> list[tuple[Path, str]]:
    """Where the paper's PPO file is looked for when neither `policy.checkpoint` nor
    $ADVRL_PAPER_PPO names it, in order, each with what it is: ``../shared/external/`` beside the
    checkout advrl runs from (none for a wheel), then beside the current directory."""
    places = []
    root = checkout_root(package_dir)
    if root is not None:
        places.append((root.parent / "shared" / "external" / PAPER_PPO_FILE, f"beside the checkout {root}"))
    cwd = Path.cwd()
    here = cwd.parent / "shared" / "external" / PAPER_PPO_FILE
    if all(here.resolve() != p.resolve() for p, _ in places):
        places.append((here, f"beside the current directory {cwd}"))
    return places


def paper_ppo_file(key: str = "policy.checkpoint", package_dir: Path | None = None) -> Path:
    """The paper's PPO file when `key` (the config key that names it) is not set: $ADVRL_PAPER_PPO
    when set (as given: a missing file is reported where it is loaded), else the first of
    `paper_ppo_places` that exists; a one-line ConfigError naming every place looked at when none does."""
    env = os.environ.get(PAPER_PPO_ENV)
    if env:
        return Path(env).expanduser()
    places = paper_ppo_places(package_dir)
    for path, _ in places:
        if path.is_file():
            return path
    looked = " nor ".join(f"{path} ({what})" for path, what in places)
    raise ConfigError(f"the paper's PPO file {PAPER_PPO_FILE} is not found: {key} and {PAPER_PPO_ENV} are not set "
                      f"and it is not at {looked}; give its path with {key}=<file> or {PAPER_PPO_ENV}=<file>")
