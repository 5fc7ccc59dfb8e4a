"""hydra/launcher=ray_local (conf/hydra/launcher/ray_local.yaml, advrl/utils/ray_launcher.py): an
address Ray cannot reach is one line naming it, before Ray starts (the plugin not installed too),
and a 2-job sweep through a local Ray runs both jobs at once and records each job's own overrides
(slow; skipped without the `ray` extra)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from advrl.config.checks import ConfigError
from advrl.utils import ray_launcher
from advrl.utils.ray_launcher import KEY, check_ray_address, host_port
from tests.conftest import REPO

needs_ray = pytest.mark.skipif(not ray_launcher.plugin_installed(),
                               reason="ray and hydra-ray-launcher are not installed (pip install -e '.[ray]')")


def closed_port() -> int:
    """A local port nothing listens on (bound, then closed)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_cli(*overrides, env=None):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "HYDRA_FULL_ERROR": "0", **(env or {})}
    return subprocess.run([sys.executable, "-m", "advrl.run", *overrides], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("address, expected", [
    ("10.0.0.5:6379", ("10.0.0.5", 6379)), ("head", ("head", 6379)),
    ("ray://head:10002", ("head", 10002)), ("ray://head", ("head", 10001)), ("ray://head/", ("head", 10001)),
])
def test_ray_addresses_parse(address, expected):
    assert host_port(address) == expected


@pytest.mark.parametrize("address", ["http://head:8265", "head:port", "ray://", ":6379"])
def test_a_non_ray_address_is_one_line_naming_it(address):
    with pytest.raises(ConfigError, match=f"{KEY}='{address}' is not a Ray address"):
        host_port(address)


def test_an_address_nothing_answers_on_is_one_line_naming_it(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    port = closed_port()
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        with pytest.raises(ConfigError) as e:
            check_ray_address(address)
        line = str(e.value)
        assert "\n" not in line and line.startswith(f"cannot reach Ray at {address} ({KEY}): nothing answers")
        assert "ray start --head" in line and f"{KEY}=null" in line


def test_an_address_that_answers_passes_and_null_or_local_start_ray_here(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        check_ray_address(f"127.0.0.1:{server.getsockname()[1]}")
    check_ray_address("local")  # no cluster to reach: a Ray started here


def test_ray_address_in_the_environment_is_checked_when_the_key_is_null(monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{closed_port()}")
    with pytest.raises(ConfigError, match=r"\(RAY_ADDRESS\): nothing answers.*unset RAY_ADDRESS"):
        check_ray_address(None)
    check_ray_address("local")  # local ignores RAY_ADDRESS, as ray.init does


@needs_ray
def test_a_cluster_ray_start_left_behind_is_checked_when_the_key_is_null(monkeypatch):
    """ray.init(address=None) joins the cluster named in /tmp/ray/ray_current_cluster; one that was
    stopped without `ray stop` would leave it retrying: one line instead."""
    from ray._private import services

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    port = closed_port()
    monkeypatch.setattr(services, "find_bootstrap_address", lambda temp_dir: f"127.0.0.1:{port}")
    with pytest.raises(ConfigError, match=rf"at 127.0.0.1:{port} \(the cluster `ray start` left on this machine\)"):
        check_ray_address(None)
    monkeypatch.setattr(services, "find_bootstrap_address", lambda temp_dir: None)
    check_ray_address(None)  # none left: a Ray started here


def test_the_callback_prints_one_line_and_exits_2_without_the_plugin(monkeypatch, capsys):
    """Hydra turns a callback's exceptions into warnings: the callback prints the line and exits itself."""
    from omegaconf import OmegaConf

    monkeypatch.setattr(ray_launcher, "plugin_installed", lambda: False)
    config = OmegaConf.create({"hydra": {"launcher": {"ray": {"init": {"address": None}}}}})
    with pytest.raises(SystemExit) as e:
        ray_launcher.StartRay().on_multirun_start(config=config)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("advrl: error: hydra/launcher=ray_local needs ray")
    assert "pip install -e '.[ray]'" in err


@needs_ray
def test_an_unreachable_cluster_fails_the_sweep_in_one_line(tmp_path):
    address = f"127.0.0.1:{closed_port()}"
    p = run_cli("-m", "task=rollout", "seed=0,1", "hydra/launcher=ray_local", f"{KEY}={address}",
                f"hydra.sweep.dir={tmp_path / 'sweep'}", env={"RAY_ADDRESS": ""})
    assert p.returncode == 2, p.stderr[-3000:]
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"advrl: error: cannot reach Ray at {address}"), p.stderr
    assert not (tmp_path / "sweep" / "0").exists()  # no job started


@pytest.mark.slow
@needs_ray
def test_a_two_job_sweep_through_a_local_ray(tmp_path):
    """Both jobs' results; their run.json holds each job's own overrides and the launcher, not the
    Ray worker's command line; no deprecation warning; on 2+ cores the two jobs overlap in time
    (num_cpus: 1 per job). Each job drives a few seconds, longer than the two workers' start-up
    can drift apart on a busy machine (one after the other, the second would start after the
    first ended, plus a worker's start-up)."""
    sweep = tmp_path / "sweep"
    p = run_cli("-m", "task=rollout", "rollout.episodes=4", "rollout.max_decisions=500", "seed=0,1",
                "torch_threads=1", "hydra/launcher=ray_local", f"hydra.sweep.dir={sweep}", env={"RAY_ADDRESS": ""})
    assert p.returncode == 0, p.stderr[-3000:]
    assert "validated against ConfigStore schema" not in p.stderr + p.stdout
    assert "Ray Launcher is launching 2 jobs" in p.stdout + p.stderr  # Ray ran them, not the default launcher
    spans = []
    for num, seed in ((0, 0), (1, 1)):
        job = sweep / str(num)
        result = json.loads((job / "rollout.json").read_text())
        assert len(result["episodes"]) == 4 and all(e["decisions"] > 0 for e in result["episodes"])
        record = json.loads((job / "run.json").read_text())
        assert record["overrides"] == ["task=rollout", "rollout.episodes=4", "rollout.max_decisions=500",
                                       f"seed={seed}", "torch_threads=1"]
        assert record["command"] == "python -m advrl.run " + " ".join(record["overrides"])
        assert record["launcher"].endswith("RayLauncher") and record["job_num"] == num
        assert "hydra/launcher=ray_local" in record["hydra_overrides"] and "default_worker" not in record["command"]
        assert record["seeds"]["seed"] == seed and (job / "finished.json").is_file()
        spans.append(((job / "run.json").stat().st_mtime, (job / "rollout.json").stat().st_mtime))
    if (os.cpu_count() or 1) >= 2:
        (start0, end0), (start1, end1) = spans
        assert max(start0, start1) < min(end0, end1), spans  # both jobs ran at once
