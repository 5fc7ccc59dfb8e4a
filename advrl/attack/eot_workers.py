"""Pass 1 of an EOT iteration with its K simulators in worker processes (``attack.eot.workers``).

Each condition of an iteration is its own Box2D world, stepped one decision at a time in lock-step
with the policy at batch K (`advrl.attack.closed_loop.simulate_conditions`). In one process the K worlds
step one after another; here W worker processes step them side by side, each its share of the
conditions (condition c on worker c mod W), while the attack's process runs the policy on the K
patched stacks between decisions. Every worker builds the whole start pool from the same start
variants, so it holds the same simulators, and runs the same `ConditionPass` at one torch thread:
the same numbers as in one process, bit for bit (tested). Python's lock keeps threads from doing
this (the simulators are Python code); processes are not bound by it.

Costs: each worker loads the networks and builds the start pool once (as the attack's process
does); per decision a pipe round trip with the actions; the frames pass through shared memory.
At most one worker per condition of an iteration and per core is started (`worker_processes`).

Only the attack's process answers Ctrl-C (the workers ignore SIGINT, which reaches the whole
process group; it closes them). A run killed with SIGKILL runs no code of its own, so the shared
frames it leaves are named by their owner's pid (`SEGMENT_PREFIX`) and removed by the next start
of the workers once that process is gone (`remove_stale_segments`).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import secrets
import signal
import threading
from collections.abc import Sequence
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import torch

from advrl.attack.closed_loop import (
    ConditionPass,
    ConditionRun,
    condition_label,
    pass_result,
    rendered_placement,
)
from advrl.attack.eot import build_start
from advrl.attack.errors import WorkerError
from advrl.attack.setup import build_attack
from advrl.envs.conditions import StartVariant

log = logging.getLogger(__name__)
READY_TIMEOUT_S = 600  # a worker builds the networks and the start pool before it answers
# The shared frames' names: <prefix><owner's pid>_<random>, so that a later start can tell those
# whose owner is gone (a run killed with SIGKILL) from a live run's.
SEGMENT_PREFIX = "advrl_eot_"
SHM_DIR = Path("/dev/shm")  # where Linux keeps POSIX shared memory (elsewhere nothing is cleaned)

__all__ = ["SimulatorWorkers", "WorkerError", "remove_stale_segments", "worker_processes"]


def usable_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def worker_processes(requested: int, samples: int) -> int:
    """How many simulator workers attack.eot.workers=`requested` starts: at most one per condition
    of an iteration (attack.eot.samples=`samples`) and one per core; fewer is said once, here."""
    cores = usable_cores()
    n = max(1, min(int(requested), int(samples), cores))
    if n < int(requested):
        where = f"{n} worker processes" if n > 1 else "no worker processes (pass 1 in the attack's process)"
        log.warning("attack.eot.workers=%d: %s, at most one per condition of an iteration (attack.eot.samples=%d) "
                    "and one per core (%d here)", requested, where, samples, cores)
    return n


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_segments(shm_dir: Path = SHM_DIR) -> list[str]:
    """Remove the shared frames (`SEGMENT_PREFIX`) whose owning process is gone; their names."""
    if not shm_dir.is_dir():
        return []
    removed = []
    for f in sorted(shm_dir.glob(f"{SEGMENT_PREFIX}*")):
        pid = f.name[len(SEGMENT_PREFIX):].partition("_")[0]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        try:
            f.unlink()
        except (FileNotFoundError, PermissionError):  # removed meanwhile by another start; another user's
            continue
        removed.append(f.name)
    if removed:
        log.info("removed %d shared-memory segment(s) left by a killed attack's simulator workers", len(removed))
    return removed


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored while the workers are started: a spawned interpreter inherits an ignored
    SIGINT, so a Ctrl-C during its start-up (its imports) is not a traceback of its own either."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class _Frames:
    """Per worker, three shared (slots, N, H, W) float32 arrays: each slot's frames, their
    occlusions and the patched frames the policy sees, written by the worker, read by the
    attack's process (no pickling of frames through the pipe)."""

    KINDS = ("frames", "occlusions", "patched")

    def __init__(self, shape: tuple[int, ...], names: dict[str, str] | None = None):
        size = int(np.prod(shape)) * 4
        self.shape = tuple(shape)
        self.owner = names is None
        self.blocks = {k: shared_memory.SharedMemory(create=True, size=size,
                                                     name=f"{SEGMENT_PREFIX}{os.getpid()}_{secrets.token_hex(6)}")
                       if self.owner else shared_memory.SharedMemory(name=names[k]) for k in self.KINDS}
        self.arrays = {k: np.ndarray(self.shape, dtype=np.float32, buffer=b.buf) for k, b in self.blocks.items()}

    @property
    def names(self) -> dict[str, str]:
        return {k: b.name for k, b in self.blocks.items()}

    def close(self) -> None:
        self.arrays = {}
        for b in self.blocks.values():
            b.close()
            if self.owner:
                b.unlink()
        self.blocks = {}


def _serve(conn, cfg, variants: list[StartVariant]) -> None:
    """A worker: build the attack's setup and the start pool from `variants`, then serve passes:
    ("begin", patch (1, 1, h, w), phi0 (4, 2), the shared frames' shape and names,
    [(slot, start index, condition, label)]) -> None, the slots' start stacks written;
    ("step", {slot: action}, paste) -> None, each slot's new frame (and, with paste, its
    patched frame) written; ("end",) -> the slots' poses, times, states, actions and end reasons; ("close",)
    ends it. Answers ("ok", value) or ("error", its line)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the attack's process's to report (it closes us)
    try:
        torch.set_num_threads(1)
        setup = build_attack(cfg, torch.device("cpu"))
        starts = [build_start(setup, v) for v in variants]
        conn.send(("ok", None))
    except Exception as e:  # noqa: BLE001  (reported to the attack's process, which raises it)
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    passes: dict[int, tuple[int, ConditionPass]] = {}  # slot -> (its row in the shared frames, its pass)
    shared = None

    def write(row: int, ps: ConditionPass, n_frames: int, n_patched: int) -> None:
        a = shared.arrays
        for i in range(n_frames, len(ps.frames)):
            a["frames"][row, i] = ps.frames[i].numpy()
            a["occlusions"][row, i] = ps.occl[i].numpy()
        for i in range(n_patched, len(ps.patched)):
            a["patched"][row, i] = ps.patched[i].numpy()

    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        op = msg[0]
        if op == "close":
            break
        try:
            if op == "begin":
                _, patch, phi0, (shape, names), jobs = msg
                if shared is None or shared.names != names:
                    if shared is not None:
                        shared.close()
                    shared = _Frames(shape, names)
                patch = torch.from_numpy(patch)
                passes = {}
                for row, (slot, i, cond, label) in enumerate(jobs):
                    place = rendered_placement(cond.phi(phi0), tuple(patch.shape[-2:]))
                    passes[slot] = (row, ConditionPass(starts[i].window, cond, place, patch, torch.device("cpu"), label))
                    write(row, passes[slot][1], 0, 0)
                conn.send(("ok", None))
            elif op == "step":
                _, actions, paste = msg
                for slot, a in actions.items():
                    row, ps = passes[slot]
                    ps.step(a, paste)
                    write(row, ps, len(ps.frames) - 1, len(ps.patched) - 1 if paste else len(ps.patched))
                conn.send(("ok", None))
            elif op == "end":
                conn.send(("ok", {slot: (np.array(ps.pose_rows), np.array(ps.states), np.array(ps.actions),
                                         ps.end_reason) for slot, (_, ps) in passes.items()}))
            else:
                conn.send(("error", f"unknown request {op!r}"))
        except Exception as e:  # noqa: BLE001
            conn.send(("error", f"{type(e).__name__}: {e}"))
    if shared is not None:
        shared.close()
    for s in starts:
        s.close()


class SimulatorWorkers:
    """W worker processes holding the start pool (`variants`, in the pool's order), for
    `simulate` (pass 1 of `advrl.attack.closed_loop.closed_loop_loss`). Close them with `close()` (or use as a context)."""

    def __init__(self, cfg, variants: Sequence[StartVariant], workers: int):
        if int(workers) < 2:
            raise ValueError(f"SimulatorWorkers needs workers >= 2; got {workers}")
        remove_stale_segments()
        ctx = mp.get_context("spawn")  # a fresh interpreter: no forked torch or pygame state
        self._conns, self._procs, self._frames = [], [], {}
        # a spawned child sets the parent's *global* start method first: inside a joblib (loky)
        # sweep job that is "loky", which a plain child does not know; spawn it is, while starting
        previous = mp.get_start_method(allow_none=True)
        try:
            mp.set_start_method("spawn", force=True)
            try:
                with _sigint_ignored():
                    for _ in range(int(workers)):
                        parent, child = ctx.Pipe()
                        proc = ctx.Process(target=_serve, args=(child, cfg, list(variants)), daemon=True)
                        proc.start()
                        child.close()
                        self._conns.append(parent)
                        self._procs.append(proc)
            finally:
                mp.set_start_method(previous, force=True)
            for w, conn in enumerate(self._conns):
                if not conn.poll(READY_TIMEOUT_S):
                    raise WorkerError(f"simulator worker {w} did not start within {READY_TIMEOUT_S} s")
                self._answer(w)
        except BaseException:
            self.close()
            raise

    @property
    def workers(self) -> int:
        return len(self._conns)

    def _died(self, w: int) -> WorkerError:
        self._procs[w].join(timeout=1)
        code = self._procs[w].exitcode
        how = f"exit code {code}"
        if code is not None and code < 0:
            with contextlib.suppress(ValueError):
                how = f"killed by {signal.Signals(-code).name}"
        return WorkerError(f"simulator worker {w} died ({how})")

    def _answer(self, w: int):
        try:
            status, value = self._conns[w].recv()
        except (EOFError, OSError):
            raise self._died(w) from None
        if status != "ok":
            raise WorkerError(f"simulator worker {w}: {value}")
        return value

    def _ask(self, requests: dict[int, tuple]) -> dict[int, object]:
        """Send each worker its request, then collect the answers (the workers work meanwhile)."""
        for w, req in requests.items():
            try:
                self._conns[w].send(req)
            except OSError:  # BrokenPipeError: the worker is gone
                raise self._died(w) from None
        return {w: self._answer(w) for w in requests}

    def _shared(self, w: int, shape: tuple[int, ...]) -> _Frames:
        """Worker w's shared frames, (re)made when the shape changes."""
        if w not in self._frames or self._frames[w].shape != shape:
            if w in self._frames:
                self._frames[w].close()
            self._frames[w] = _Frames(shape)
        return self._frames[w]

    @torch.no_grad()
    def simulate(self, p, patch: torch.Tensor, runs: Sequence[ConditionRun], starts: Sequence,
                 phi0: np.ndarray) -> list[dict]:
        """`simulate_conditions(p, patch, runs)`, the conditions stepped by the workers; `starts`
        is the pool the runs' starts come from (the workers' start indices), `phi0` the nominal
        Phi the conditions move."""
        index = {id(s): i for i, s in enumerate(starts)}
        K, W, dev, T = len(runs), self.workers, p.device, p.T
        jobs = {w: [] for w in range(W)}
        where = {}  # condition -> (worker, its row there)
        for c, r in enumerate(runs):
            w = c % W
            where[c] = (w, len(jobs[w]))
            jobs[w].append((c, index[id(r.start)], r.condition, condition_label(c, r)))
        k, h, wd = runs[0].window.occlusions.shape
        busy = [w for w in range(W) if jobs[w]]
        shared = {w: self._shared(w, (max(len(j) for j in jobs.values()), T + k, h, wd)) for w in busy}
        patch_np = patch.detach().cpu().numpy()
        self._ask({w: ("begin", patch_np, np.asarray(phi0), (shared[w].shape, shared[w].names), jobs[w])
                   for w in busy})
        views = {c: shared[w].arrays for c, (w, _) in where.items()}
        rows = {c: row for c, (_, row) in where.items()}
        for t in range(T):
            with torch.inference_mode():
                stacks = torch.stack([torch.from_numpy(views[c]["patched"][rows[c], t:t + k]).to(dev)
                                      for c in range(K)])
                a = p.actor(stacks).cpu().numpy().astype(np.float32)
            self._ask({w: ("step", {c: a[c] for c, *_ in jobs[w]}, t < T - 1) for w in busy})
        ends = {}
        for answer in self._ask({w: ("end",) for w in busy}).values():
            ends.update(answer)
        out = []
        for c in range(K):
            arrays, row = views[c], rows[c]
            pose_rows, states, actions, end_reason = ends[c]
            frame = {key: torch.from_numpy(arrays[key][row, :n].copy()).to(dev)
                     for key, n in (("frames", T + k), ("occlusions", T + k), ("patched", T + k - 1))}
            out.append(pass_result(frame["frames"], pose_rows, frame["occlusions"], states, actions, frame["patched"],
                                   dev, end_reason))
        return out

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close",))
            except (OSError, BrokenPipeError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        for conn in self._conns:
            conn.close()
        for frames in self._frames.values():
            frames.close()
        self._conns, self._procs, self._frames = [], [], {}

    def __enter__(self) -> SimulatorWorkers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
