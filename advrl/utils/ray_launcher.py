"""Ray for `hydra/launcher=ray_local` (conf/hydra/launcher/ray_local.yaml): started or joined before the sweep.

A Hydra callback (`hydra.callbacks.ray_start`) runs at the start of the sweep, before the launcher is
made: it checks that the plugin is installed (the `ray` extra), that a cluster's address answers on
its port within `PROBE_S` seconds, and calls ``ray.init(**hydra.launcher.ray.init)`` itself; the
plugin then finds Ray running and uses it. Any failure is one line naming the address, exit status 2
(without this, an address whose port refuses leaves `ray.init` retrying for minutes, and others end
in a traceback). The line is printed here: Hydra turns a callback's exceptions into warnings.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import sys
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from advrl.config.checks import ConfigError

log = logging.getLogger(__name__)

KEY = "hydra.launcher.ray.init.address"
PROBE_S = 5.0  # how long a cluster's port has to answer
DEFAULT_PORTS = {"": 6379, "ray": 10001}  # the head's GCS port (`ray start --head`); Ray Client's port
FORMS = "use null (a Ray on this machine), auto, <host>:<port> or ray://<host>:<port>"


def plugin_installed() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("ray", "hydra_plugins.hydra_ray_launcher"))


def host_port(address: str) -> tuple[str, int]:
    """(host, port) of a Ray address: ``host[:port]`` (the head's GCS) or ``ray://host[:port]`` (Ray Client)."""
    scheme, _, rest = address.rpartition("://")
    rest = rest.rstrip("/")
    host, colon, port = rest.rpartition(":")
    if not colon:
        host, port = rest, str(DEFAULT_PORTS.get(scheme, ""))
    if scheme not in DEFAULT_PORTS or not host or not port.isdigit():
        raise ConfigError(f"{KEY}={address!r} is not a Ray address: {FORMS}")
    return host, int(port)


LEFT = "the cluster `ray start` left on this machine"


def unreachable(address: str, where: str, why: str) -> ConfigError:
    fix = {KEY: f"start it there (`ray start --head` on its head node) or set {KEY}=null for a Ray on this machine",
           "RAY_ADDRESS": "start it there (`ray start --head` on its head node) or unset RAY_ADDRESS for a Ray on "
                          "this machine",
           LEFT: f"start it again (`ray start --head`) or set {KEY}=local for a new Ray on this machine"}[where]
    return ConfigError(f"cannot reach Ray at {address} ({where}): {why}; {fix}")


def cluster_address(address: str | None) -> tuple[str | None, str]:
    """The cluster ``ray.init(address=address)`` joins (None: it starts a Ray here) and where that came
    from. As Ray looks it up: an address is used as given, `local` starts a Ray here; null and `auto`
    take RAY_ADDRESS, else the cluster `ray start` left on this machine; for null, else a Ray here;
    for `auto`, else any Ray running here, else none (an error)."""
    if address == "local":
        return None, KEY
    if address is not None and address != "auto":
        return address, KEY
    if os.environ.get("RAY_ADDRESS"):
        return os.environ["RAY_ADDRESS"], "RAY_ADDRESS"
    try:
        from ray._private import services
    except ImportError:  # Ray's own lookup moved: ray.init does it
        return None, LEFT
    if address is None:
        return services.find_bootstrap_address(None), LEFT
    try:
        return services.canonicalize_bootstrap_address("auto"), LEFT
    except (ConnectionError, ValueError):
        raise unreachable("auto", KEY, "no running Ray cluster found on this machine or in RAY_ADDRESS") from None


def check_ray_address(address: str | None, timeout: float = PROBE_S) -> None:
    """Raise a one-line ConfigError if the cluster Ray would join (`cluster_address`) does not answer on its port."""
    address, where = cluster_address(address)
    if address is None:
        return
    host, port = host_port(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        raise unreachable(address, where, f"nothing answers on {host}:{port} ({e.strerror or e})") from None


def start_ray(launcher: DictConfig) -> None:
    """Check, then ``ray.init(**launcher.ray.init)`` unless Ray is already up; ConfigError on any failure."""
    if not plugin_installed():
        from advrl.utils.install import install_hint

        raise ConfigError("hydra/launcher=ray_local needs ray and hydra-ray-launcher (the ray extra), which are not "
                          f"installed: {install_hint('ray')}")
    init = OmegaConf.to_container(launcher.ray.init, resolve=True) if launcher.ray.get("init") else {}
    check_ray_address(init.get("address"))
    import ray

    if ray.is_initialized():
        return
    log.info("Starting Ray: ray.init(%s)", ", ".join(f"{k}={v!r}" for k, v in init.items()))
    try:
        ray.init(**init)
    except Exception as e:  # Ray's own errors (ConnectionError, RuntimeError, ValueError, ...): one line
        why = (str(e).strip().splitlines() or [type(e).__name__])[0]
        address, where = cluster_address(init.get("address"))
        if address is None:
            raise ConfigError(f"cannot start Ray on this machine: {why}") from None
        raise unreachable(address, where, why) from None


class StartRay(Callback):
    """`hydra.callbacks.ray_start` in conf/hydra/launcher/ray_local.yaml."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            start_ray(config.hydra.launcher)
        except ConfigError as e:
            print(f"advrl: error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
