"""Structured config schemas (dataclasses in Hydra's ConfigStore).

Hydra checks types at composition (``env.action_repeat=abc`` fails there, naming the key).
Ranges and choices are checked by each dataclass's ``__post_init__``, which runs when
`validate` turns the composed config into objects, before any task starts; each failure is one
`ConfigError` line naming the key, the bad value and what is allowed.

`conf/config.yaml` lists ``config_schema`` first in its defaults, so every group's YAML merges
onto the typed schema: a YAML file or override can only set keys the schema knows.
"""

from __future__ import annotations

import re
from dataclasses import InitVar, asdict, dataclass, field, fields, replace
from pathlib import Path

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from advrl.config.checks import (  # noqa: F401  (re-exported: the schema's vocabulary)
    ConfigError,
    check_choice,
    check_float,
    check_inside,
    check_int,
    check_seeds,
)
from advrl.config.seconds import HORIZON_S, START_NOISE_S, START_SHIFT_S, decisions, seconds_of
from advrl.policy.config import PolicyConfig, PolicyTrainConfig
from advrl.world_model.config import WorldModelConfig

ASSETS = Path(__file__).resolve().parents[1] / "assets"
WORLD_MODEL_ASSET = ASSETS / "world_model"
ASSET_PREFIX = "asset:"  # world_model.checkpoint=asset:<name>: the shipped checkpoint advrl/assets/<name>

TASKS = ("rollout", "train_policy", "eval_policy", "collect", "train_world_model", "eval_world_model", "attack",
         "robustness")
ATTACK_MODES = ("closed_loop", "imagination", "search", "digital", "ensemble")
ENSEMBLE_MEMBERS = ("closed_loop", "search", "imagination")  # the methods attack.mode=ensemble may run
SEARCH_METHODS = ("square", "nes")
SEARCH_LOSSES = ("final", "path")
SEARCH_QUERIES = 2000  # attack.queries when null with attack.mode=search
ATTACK_SELECTIONS = ("physical", "loss", "model")
SIMULATED = ("closed_loop", "search", "digital", "ensemble")  # the modes with the simulator in the loop (selected in the world)
EOT_MODES = ("closed_loop", "search", "imagination")  # the modes attack.eot averages over conditions (imagination: rows of the unrolled model's batch)
# The attack settings only some methods read: {key: whether the attack `a` (an `AttackConfig`:
# its mode, under attack.mode=ensemble its members) reads it} (`AttackConfig.reads`). A run's
# TensorBoard hparams leave out those it does not read, and its metrics.json records those as None.
MODE_SETTINGS = {
    "attack.queries": lambda a: "search" in a.members(),
    "attack.search": lambda a: "search" in a.members(),
    "attack.ensemble": lambda a: a.mode == "ensemble",
    "attack.ensemble_warm_start": lambda a: a.mode == "ensemble",
    "attack.ensemble_iterations": lambda a: a.mode == "ensemble",
    "attack.imagination": lambda a: "imagination" in a.members(),
    "attack.view": lambda a: "imagination" in a.members() and a.imagination == "render",  # the renderer's ground
}
SCENARIO_KINDS = ("straight", "left", "right")
MAX_T = 500  # decisions: the longest attack window
# {key in simulated seconds: the key in decisions it sets} (the validated Config holds the decisions)
SECONDS_KEYS = {"attack.horizon_s": "attack.T", "attack.eot.start_shift_s": "attack.eot.start_shift"}
DEVICES = ("auto", "cpu", "cuda")


# --- groups ------------------------------------------------------------------------------------
@dataclass
class EnvConfig:
    """The simulator and the agent's view of it (one action repeat used everywhere)."""

    id: str = "advrl/CarRacing-v0"
    renderer: str = "fast"
    action_repeat: int = 2
    frame_stack: int = 4
    max_episode_steps: int = 1000

    def __post_init__(self):
        from advrl.envs import ENV_ID
        from advrl.envs.car_racing import RENDERERS

        if self.id != ENV_ID:  # every env here is advrl's CarRacing: its snapshots and renderers are what the attack needs
            raise ConfigError(f"env.id={self.id!r} is not allowed: allowed {ENV_ID} (the only env advrl builds; to lay a "
                              f"patch in another CarRacing env, wrap it in advrl.envs.wrappers.GroundPatch)")
        check_choice("env.renderer", self.renderer, RENDERERS)
        check_int("env.action_repeat", self.action_repeat, 1, 50)
        check_int("env.frame_stack", self.frame_stack, 1, 16)
        check_int("env.max_episode_steps", self.max_episode_steps, 1)


@dataclass
class RolloutConfig:
    """task=rollout: step the env and report its speed."""

    episodes: int = 2
    max_decisions: int = 200
    actor: str = "random"  # random | straight | expert

    def __post_init__(self):
        check_int("rollout.episodes", self.episodes, 1)
        check_int("rollout.max_decisions", self.max_decisions, 1)
        check_choice("rollout.actor", self.actor, ("random", "straight", "expert"))


@dataclass
class RobustEvalConfig:
    """`eval.robust`: the returned patch judged on held-out conditions (placement, start state,
    appearance) drawn from attack.eot's ranges with their own seed (advrl/attack/robust.py)."""

    conditions: int = 50   # held-out conditions, each rolled out physically (0: no robust block)
    seed: int = 20220523   # their seed: not the attack's, so none is one the attack trained on

    def __post_init__(self):
        check_int("eval.robust.conditions", self.conditions, 0, 10000)
        check_int("eval.robust.seed", self.seed, 0)


@dataclass
class EvalConfig:
    seeds: list[int] = field(default_factory=lambda: list(range(10000, 10020)))
    success_radius: float = 3.0
    random_patches: int = 10  # the random baseline: patches uniform in the same eps box
    renderer: str = "gymnasium"  # who draws the patch on the ground in the judged evaluation
    margin: bool = True  # the margin check (Phi moved a little, the patch a little lighter and darker); false: skipped
    robust: RobustEvalConfig = field(default_factory=RobustEvalConfig)

    def __post_init__(self):
        from advrl.envs.car_racing import RENDERERS

        check_choice("eval.renderer", self.renderer, RENDERERS)
        check_seeds("eval.seeds", self.seeds)
        check_float("eval.success_radius", self.success_radius, 0.0, None, lo_open=True)
        check_int("eval.random_patches", self.random_patches, 1, 1000)


@dataclass
class PlacementConfig:
    """Where the scenario finder puts Phi (see advrl/attack/scenario.py)."""

    ahead: float = 24.0
    max_ahead: float | None = 36.0  # search ahead .. max_ahead (steps of 4) for the longest in view (null: ahead only)
    length: float = 18.0
    depth: float = 15.0
    gap: float = 1.0
    side: str = "auto"
    min_in_view: float = 0.6

    def __post_init__(self):
        check_float("scenario.placement.ahead", self.ahead, 0.0, 60.0)
        if self.max_ahead is not None:
            check_float("scenario.placement.max_ahead", self.max_ahead, self.ahead, 60.0)
        check_float("scenario.placement.length", self.length, 0.5, 60.0)
        check_float("scenario.placement.depth", self.depth, 0.5, 60.0)
        check_float("scenario.placement.gap", self.gap, 0.0, 30.0)
        check_choice("scenario.placement.side", self.side, ("auto", "left", "right"))
        check_float("scenario.placement.min_in_view", self.min_in_view, 0.0, 1.0)


@dataclass
class ScenarioConfig:
    """A scenario is made by code for any seed: the kind of window, and where Phi goes."""

    kind: str = "straight"
    seed: int = 2
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    min_start: int = 30          # decisions; after the zoom animation of the first second
    max_decisions: int = 450     # how far the finder looks
    target: str = "swerve_own_gas"  # the scripted off-road manoeuvre: swerve_own_gas (the policy's own pedals) | swerve (benign throttle) | stop
    target_gas: float = 0.3      # the `stop` manoeuvre's throttle while it steers off
    # world units: the target ends at least this far from where the benign car ends from the same
    # start (every condition's own start too), so no condition is won without a patch
    target_separation: float = 6.0
    cache_dir: str | None = None  # null: the user's cache directory (advrl.utils.paths), not the working directory
    window_T: int | None = None  # the finder's window length (>= attack.T; null: attack.T): one start for a sweep over T
    # simulated seconds: the window's first this many decide its kind and must show Phi (null: all of it);
    # the finder takes the nearest whole number of decisions at env.action_repeat, at least 1
    view_seconds: float | None = None
    # the finder passes over a window whose target a car steered towards it only on the decisions
    # with Phi in view ends farther than eval.success_radius from (advrl.attack.scenario.target_reach)
    reachable: bool = False

    def __post_init__(self):
        check_choice("scenario.kind", self.kind, SCENARIO_KINDS)
        if not isinstance(self.reachable, bool):
            raise ConfigError(f"scenario.reachable={self.reachable!r} must be true or false")
        if self.window_T is not None:
            check_int("scenario.window_T", self.window_T, 1, 10_000)
        check_int("scenario.seed", self.seed, 0, 2**31 - 1)
        check_int("scenario.min_start", self.min_start, 0)
        check_int("scenario.max_decisions", self.max_decisions, 1)
        check_choice("scenario.target", self.target, ("swerve", "swerve_own_gas", "stop"))
        check_float("scenario.target_gas", self.target_gas, 0.0, 1.0)
        check_float("scenario.target_separation", self.target_separation, 0.0, 200.0)
        if self.view_seconds is not None:
            check_float("scenario.view_seconds", self.view_seconds, 0.0, 20.0, lo_open=True)

    def cache_directory(self) -> Path:
        """Where scenarios are cached: `cache_dir`, else the user's cache directory."""
        from advrl.utils.paths import user_cache_dir

        return Path(self.cache_dir).expanduser() if self.cache_dir else user_cache_dir() / "scenarios"


@dataclass
class EnsembleIterations:
    """`attack.ensemble_iterations`: a gradient member's own budget under attack.mode=ensemble where
    it differs from attack.iterations (null: attack.iterations), so that the ensemble's worst case
    fits a budget; the search's budget is attack.queries. A method not in attack.ensemble leaves
    its entry unread (the benchmark's budget for the unrolled model stays set when a command runs
    [search, closed_loop])."""

    closed_loop: int | None = None
    imagination: int | None = None

    def __post_init__(self):
        for name, value in self.given().items():
            check_int(f"attack.ensemble_iterations.{name}", value, 1)

    def given(self) -> dict[str, int]:
        """{member: its iterations} for the members given one."""
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass
class StopConfig:
    """`attack.stop`: end the attack before attack.iterations (both null, the default: run them all,
    the paper's setting). The iterations run, the best patch's and the first success's are in
    metrics.json's timing."""

    after_success: int | None = None  # once this many physical checks in a row (attack.select_every apart) succeeded with the margin
    margin: float = 0.8               # a check counts when the car ends within eval.success_radius * margin of the target
    patience: int | None = None       # after this many iterations without a new best loss

    def __post_init__(self):
        if self.after_success is not None:
            check_int("attack.stop.after_success", self.after_success, 1)
        check_float("attack.stop.margin", self.margin, 0.0, 1.0, lo_open=True)
        if self.patience is not None:
            check_int("attack.stop.patience", self.patience, 1)

    @property
    def on(self) -> bool:
        return self.after_success is not None or self.patience is not None

    def record(self) -> dict | None:
        """The settings as metrics.json and no_scenario.json record them (None: off)."""
        return ({"after_success": self.after_success, "margin": self.margin, "patience": self.patience}
                if self.on else None)


@dataclass
class EotConfig:
    """`attack.eot`: expectation over transformation (advrl/attack/eot.py). Each iteration draws
    `samples` conditions and the loss is their mean; samples=1 is the paper's single nominal
    condition. The ranges also define the held-out conditions of `eval.robust`."""

    samples: int = 1            # K conditions per iteration (1: off, the paper's setting)
    along: float = 0.5          # world units: Phi shifted uniformly in +-along along the road
    across: float = 0.5         # world units: and +-across across it
    rotation: float = 5.0       # degrees: and rotated about its centre by +-rotation
    # the window start moved by a whole number of decisions in +-start_shift: set in simulated seconds
    # by start_shift_s (null: 0.04 s), the nearest whole number of decisions at env.action_repeat
    # (halves up; repeat 2: 1, repeat 8: 0), or in decisions by start_shift (not both). The validated
    # Config holds the decisions in start_shift (and start_shift_s null)
    start_shift: int | None = None
    start_shift_s: float | None = None
    start_noise: float = 0.1    # std of the noise on the benign steering and gas before the window start
    # simulated seconds before the window start whose steering and gas get the noise: the nearest whole
    # number of decisions at env.action_repeat, halves up (repeat 2: 10, repeat 8: 3)
    start_noise_s: float = START_NOISE_S
    gain: float = 0.03          # the patch's luminance scaled by 1 +- gain (printing, lighting)
    offset: float = 3.0         # gray levels (of 256) added, in +-offset
    starts: int = 16            # start states the training conditions draw from, K different ones per iteration (>= samples)
    validation: int = 8         # conditions the returned patch is chosen on (the nominal one first)
    validate_every: int = 50    # iterations between validation checks (attack.select=physical)
    # true: every iteration's first condition is the nominal one (the scenario's start and Phi, the
    # patch as optimised: what the benchmark and Table II judge), the other samples - 1 drawn from the
    # rest of the pool; false: all K drawn (the nominal start one of the pool's)
    nominal: bool = False
    # processes stepping an iteration's K simulators side by side (advrl/attack/eot_workers.py); 1: the
    # attack's own process. The same numbers either way; > 1 pays on a machine with the cores for them
    workers: int = 1

    def __post_init__(self):
        check_int("attack.eot.samples", self.samples, 1, 256)
        for key in ("along", "across", "start_noise", "gain", "offset"):
            check_float(f"attack.eot.{key}", getattr(self, key), 0.0)
        check_float("attack.eot.gain", self.gain, 0.0, 1.0, hi_open=True)
        check_float("attack.eot.rotation", self.rotation, 0.0, 45.0)
        if self.start_shift is not None and self.start_shift_s is not None:
            raise ConfigError(f"attack.eot.start_shift={self.start_shift} and attack.eot.start_shift_s="
                              f"{self.start_shift_s:g} are both given: allowed one of them (start_shift_s in "
                              f"simulated seconds, start_shift in decisions; set the other to null)")
        if self.start_shift is not None:
            check_int("attack.eot.start_shift", self.start_shift, 0, 10)
        if self.start_shift_s is not None:
            check_float("attack.eot.start_shift_s", self.start_shift_s, 0.0, 1.0)
        check_float("attack.eot.start_noise_s", self.start_noise_s, 0.0, 10.0)
        check_int("attack.eot.starts", self.starts, 1, 256)
        check_int("attack.eot.validation", self.validation, 1, 256)
        check_int("attack.eot.validate_every", self.validate_every, 1)
        check_int("attack.eot.workers", self.workers, 1, 64)
        if not isinstance(self.nominal, bool):
            raise ConfigError(f"attack.eot.nominal={self.nominal!r} must be true or false")
        if self.nominal and self.samples < 2:
            raise ConfigError(f"attack.eot.nominal=true with attack.eot.samples={self.samples}: allowed with "
                              f"attack.eot.samples >= 2 (one condition is the nominal one alone, the paper's setting)")
        if self.starts < self.samples:
            raise ConfigError(f"attack.eot.starts={self.starts} is below attack.eot.samples={self.samples}: allowed "
                              f">= attack.eot.samples (each iteration's conditions start from different starts)")

    @property
    def on(self) -> bool:
        return self.samples > 1

    def record(self) -> dict:
        """The settings as metrics.json and no_scenario.json record them (the pool and
        attack.eot.nominal None when off)."""
        return {"samples": self.samples, "starts": self.starts if self.on else None,
                "nominal": self.nominal if self.on else None}

    def noise_decisions(self, action_repeat: int) -> int:
        """The decisions before the window start whose steering and gas get the start noise
        (start_noise_s at `action_repeat`)."""
        return decisions(self.start_noise_s, action_repeat)


@dataclass
class SearchConfig:
    """`attack.search`: the gradient-free search of attack.mode=search (advrl/attack/search.py).
    Each step rolls `population` candidate patches out together in the simulator (env.renderer),
    each scored by `loss` on its real poses."""

    method: str = "square"         # square (random blocks set to +-eps, kept when the loss drops) | nes (antithetic NES, rank-normalised, Adam)
    loss: str = "final"            # a rollout's score: final (its final distance to the target) | path (1/T sum ||xy_t - xy*_t||^2)
    population: int = 8            # candidate patches per step, one policy batch per decision
    # the stages' block grids [h, w], coarse to fine, each an equal share of attack.queries, nearest-
    # upsampled to attack.patch_hw; null: one stage at attack.patch_hw
    resolutions: list[list[int]] | None = None
    square_size: float = 0.5       # square: the share of a stage's blocks the first squares cover (then halved on the Square attack's schedule)
    sigma: float = 0.2             # nes: the perturbations' std, in normalised gray
    lr: float = 0.1                # nes: Adam's step

    def __post_init__(self):
        check_choice("attack.search.method", self.method, SEARCH_METHODS)
        check_choice("attack.search.loss", self.loss, SEARCH_LOSSES)
        check_int("attack.search.population", self.population, 2 if self.method == "nes" else 1, 256)
        check_float("attack.search.square_size", self.square_size, 0.0, 1.0, lo_open=True)
        check_float("attack.search.sigma", self.sigma, 0.0, 2.0, lo_open=True)
        check_float("attack.search.lr", self.lr, 0.0, None, lo_open=True)
        if self.resolutions is not None:
            if len(self.resolutions) == 0:
                raise ConfigError("attack.search.resolutions=[] is empty: give at least one [height, width] (or null: "
                                  "attack.patch_hw)")
            for hw in self.resolutions:
                if len(hw) != 2:
                    raise ConfigError(f"attack.search.resolutions has {list(hw)!r}: each stage must be [height, width]")
                for v in hw:
                    check_int("attack.search.resolutions", v, 1, 96)

    def stages(self, patch_hw) -> list[tuple[int, int]]:
        """The stages' block grids (h, w), coarse to fine (null: one stage at `patch_hw`)."""
        return [tuple(int(v) for v in hw) for hw in (self.resolutions or [patch_hw])]


IMAGINATIONS = ("render", "vae")   # attack.imagination: the unrolled model's frames
VIEW_MAPS = ("rasterised", "learned")  # attack.view.map: where the renderer's ground comes from


@dataclass
class ViewConfig:
    """`attack.view`: the ground the unrolled model's differentiable renderer draws
    (attack.imagination=render, advrl/attack/unrolled.py; attack.view_gradient's renderer reads it
    too, advrl/attack/view_gradient.py): the track's polygons rasterised, or the
    attacker's map learned from the frames of `rollouts` recorded drives of the window (the benign
    one and ones with steering noise, so the map covers where an attacked car can go)."""

    map: str = "rasterised"
    texels_per_unit: float = 4.0  # the map's resolution, texels per world unit
    rollouts: int = 32            # learned map: recorded drives of the window it is built from (fewer leave an attacked car's view uncovered)
    # the reward digits follow the score along the unroll (advrl/envs/score.py: the time penalty and the
    # tiles its wheels reach); false: the window start's digits held over the window
    score: bool = False

    def __post_init__(self):
        check_choice("attack.view.map", self.map, VIEW_MAPS)
        check_float("attack.view.texels_per_unit", self.texels_per_unit, 0.0, 32.0, lo_open=True)
        check_int("attack.view.rollouts", self.rollouts, 1, 256)
        if not isinstance(self.score, bool):
            raise ConfigError(f"attack.view.score={self.score!r} must be true or false")


@dataclass
class AttackConfig:
    """Eq. 5 / Alg. 1. eps bounds the patch's gray level around mid grey: |value| <= eps in the
    paper's normalised gray (the official code's convention; eps = 1 spans black to white)."""

    mode: str = "closed_loop"
    objective: str = "state"       # state (target path through g, ours) | frame (the paper's Eq. 5) | untargeted (the benign path's deviation)
    eps: float = 0.9
    # the horizon: in simulated seconds by horizon_s (null: 1.0 s), T = horizon_s * 50 / env.action_repeat
    # decisions to the nearest whole one (halves up; 1.0 s: T 25 at repeat 2, 6 at repeat 8), or in
    # decisions by T (the paper's unit), not both. The validated Config holds the decisions in T (and
    # horizon_s null)
    T: int | None = None
    horizon_s: float | None = None
    iterations: int = 1000
    lr: float | None = None        # null: the objective's default (DEFAULT_LR in advrl/attack/optimise.py)
    patch_hw: list[int] = field(default_factory=lambda: [25, 30])
    init_std: float = 1.0          # N(0, init_std) then clamped into [-eps, eps], as the official code
    pose_gradient: bool = True     # gradients also through g into later car poses (see attack/optimise.py)
    exact_gradient: bool = False   # the closed loop's gradient of the renderer model itself (slower) instead of the bilinear composite's
    # the closed loop's frames also carry, in the backward pass, how the whole view (road, grass, car,
    # dashboard) moves with g's car states: the differentiable renderer's derivative (advrl/attack/view_gradient.py)
    view_gradient: bool = False
    patience: int | None = None    # iterations without a new best, then back to the best patch, lr * lr_decay; null: plain Adam
    lr_decay: float = 0.5          # the back-tracking's step factor (down to 1/16 of lr)
    restarts: int = 1              # starting patches tried before the rest of the budget goes on from the best (1: one start)
    explore: float = 0.4           # the fraction of attack.iterations the starts share
    select: str | None = None      # the patch returned: physical (judged in the world) | loss; null: physical in closed_loop, loss in imagination
    select_every: int = 10         # iterations per physical check (attack.select=physical)
    log_every: int = 10            # iterations between TensorBoard images
    save_every: int = 50           # iterations between resumable attack states
    resume: bool = True            # pick up from the run directory's attack state if present
    stop: StopConfig = field(default_factory=StopConfig)  # early stopping (off by default)
    eot: EotConfig = field(default_factory=EotConfig)     # expectation over conditions (off by default)
    # attack.mode=search: its budget in rollouts of the window (one patch, one condition each; null:
    # SEARCH_QUERIES), and its own settings
    queries: int | None = None
    search: SearchConfig = field(default_factory=SearchConfig)
    # attack.mode=ensemble: its members, run in this order, each on its own budget (attack.iterations,
    # the search attack.queries), the best physically judged patch returned; warm start: each member
    # after the first starts from the best judged patch so far (false: from the initial patch)
    ensemble: list[str] = field(default_factory=lambda: ["closed_loop", "search"])
    ensemble_warm_start: bool = True
    ensemble_iterations: EnsembleIterations = field(default_factory=EnsembleIterations)
    # attack.mode=imagination's unrolled model: render (the policy sees the differentiable renderer's
    # frames of g's states, `attack.view`) | vae (the world model's decoded frames, the paper's)
    imagination: str = "render"
    view: ViewConfig = field(default_factory=ViewConfig)
    # true for an ensemble member's attack.* (`member`), not a config key: the member runs beside
    # the others, so the checks of what they read are the ensemble's (the search member leaves
    # attack.lr, attack.patience and attack.restarts to the gradient members)
    ensemble_member: InitVar[bool] = False

    def __post_init__(self, ensemble_member: bool = False):
        check_choice("attack.mode", self.mode, ATTACK_MODES)
        self._check_search(ensemble_member)
        check_choice("attack.objective", self.objective, ("state", "frame", "untargeted"))
        check_float("attack.eps", self.eps, 0.0, 1.0, lo_open=True)
        if self.T is not None and self.horizon_s is not None:
            raise ConfigError(f"attack.T={self.T} and attack.horizon_s={self.horizon_s:g} are both given: allowed "
                              f"one of them (attack.horizon_s in simulated seconds, attack.T in decisions; to replace "
                              f"the one an +experiment sets, set it to null)")
        if self.T is not None:
            check_int("attack.T", self.T, 1, MAX_T)
        if self.horizon_s is not None:
            check_float("attack.horizon_s", self.horizon_s, 0.0, 60.0, lo_open=True)
        check_int("attack.iterations", self.iterations, 1)
        if self.lr is not None:
            check_float("attack.lr", self.lr, 0.0, None, lo_open=True)
        if len(self.patch_hw) != 2:
            raise ConfigError(f"attack.patch_hw={list(self.patch_hw)!r} must be [height, width]")
        for v in self.patch_hw:
            check_int("attack.patch_hw", v, 1, 96)
        check_float("attack.init_std", self.init_std, 0.0)
        if self.patience is not None:
            check_int("attack.patience", self.patience, 1)
        check_float("attack.lr_decay", self.lr_decay, 0.0, 1.0, lo_open=True)
        check_int("attack.restarts", self.restarts, 1, 100)
        check_float("attack.explore", self.explore, 0.0, 1.0, lo_open=True, hi_open=True)
        if self.select is not None:
            check_choice("attack.select", self.select, ATTACK_SELECTIONS)
        check_int("attack.select_every", self.select_every, 1)
        check_int("attack.log_every", self.log_every, 1)
        check_int("attack.save_every", self.save_every, 1)
        check_choice("attack.imagination", self.imagination, IMAGINATIONS)
        if self.select == "model" and not (self.mode == "imagination" and self.imagination == "render"
                                           and self.objective == "state"):
            raise ConfigError(f"attack.select=model with attack.mode={self.mode}, attack.imagination={self.imagination}, "
                              f"attack.objective={self.objective}: allowed only with attack.mode=imagination, "
                              f"attack.imagination=render and attack.objective=state (the patch chosen on the "
                              f"unrolled model's validation rows by the state objective)")
        if self.stop.after_success is not None and (self.select or ("physical" if self.mode in SIMULATED
                                                                    else "loss")) != "physical":
            raise ConfigError(f"attack.stop.after_success={self.stop.after_success} needs the physical checks: "
                              f"allowed only with attack.select=physical (attack.mode="
                              f"{', '.join(SIMULATED[:-1])} or {SIMULATED[-1]})")
        if self.eot.on and self.mode == "digital":
            raise ConfigError(f"attack.mode=digital with attack.eot.samples={self.eot.samples}: the digital upper bound "
                              f"is one condition's (its patches are the nominal window's frames'): allowed "
                              f"attack.eot.samples=1")
        if self.eot.on and self.mode == "imagination" and self.imagination != "render":
            raise ConfigError(f"attack.imagination={self.imagination!r} with attack.eot.samples={self.eot.samples}: "
                              f"the unrolled model over conditions is the differentiable renderer's: allowed "
                              f"attack.imagination='render'")
        if self.eot.on:
            for key, value, allowed in (("attack.mode", self.mode, EOT_MODES),
                                        ("attack.objective", self.objective, ("state",)),
                                        ("attack.exact_gradient", self.exact_gradient, (False,))):
                # an ensemble runs the robust patch through its members' modes (checked in `_check_ensemble`)
                if value not in allowed and not (key == "attack.mode" and value == "ensemble"):
                    raise ConfigError(f"{key}={value!r} with attack.eot.samples={self.eot.samples}: the robust "
                                      f"patch is built for {key}={' or '.join(map(repr, allowed))} only")
        self._check_ensemble()
        if not ensemble_member:  # checked once on the ensemble: its other members leave it to closed_loop
            self._check_view_gradient()

    def _check_view_gradient(self) -> None:
        """attack.view_gradient=true: the closed loop's backward pass along g's chain, one line otherwise."""
        if not self.view_gradient:
            return
        if "closed_loop" not in self.members():
            raise ConfigError(f"attack.view_gradient=true with attack.mode={self.mode}: allowed only with "
                              f"attack.mode=closed_loop, or attack.mode=ensemble with closed_loop in attack.ensemble "
                              f"(it is the closed loop's backward pass)")
        if not self.pose_gradient:
            raise ConfigError("attack.view_gradient=true with attack.pose_gradient=false: allowed only with "
                              "attack.pose_gradient=true (the car states' gradient comes through g's chain)")

    def members(self) -> list[str]:
        """The methods this attack runs: attack.ensemble's under attack.mode=ensemble, else attack.mode."""
        return list(self.ensemble) if self.mode == "ensemble" else [self.mode]

    def reads(self, key: str) -> bool:
        """Whether this attack's methods read the setting `key` (one of `MODE_SETTINGS`, or a key
        under one; any other attack key: every method reads it)."""
        for setting, read in MODE_SETTINGS.items():
            if key == setting or key.startswith(setting + "."):
                return read(self)
        return True

    def member(self, name: str) -> AttackConfig:
        """attack.* as the ensemble's member `name` runs it: that mode, the query budget only for the
        search, judged in the world as every member is (re-checked as a member: a member's one-line
        errors)."""
        return replace(self, mode=name, queries=self.queries if name == "search" else None, select="physical",
                       iterations=self.ensemble_iterations.given().get(name, self.iterations), ensemble_member=True)

    def _check_ensemble(self) -> None:
        """attack.ensemble's members (at least two of ENSEMBLE_MEMBERS, none twice) and, under
        attack.mode=ensemble, each member's own checks, one line each."""
        members = self.ensemble
        if isinstance(members, str) or not all(isinstance(m, str) for m in members):
            raise ConfigError(f"attack.ensemble={members!r}: allowed a list of methods, e.g. [closed_loop, search]")
        for m in members:
            if m not in ENSEMBLE_MEMBERS:
                raise ConfigError(f"attack.ensemble={list(members)!r} has {m!r}: allowed members "
                                  f"{', '.join(ENSEMBLE_MEMBERS)}")
        if len(members) < 2:
            raise ConfigError(f"attack.ensemble={list(members)!r}: allowed at least two members of "
                              f"{', '.join(ENSEMBLE_MEMBERS)} (one method alone is attack.mode={members[0] if members else 'closed_loop'})")
        repeated = sorted({m for m in members if list(members).count(m) > 1})
        if repeated:
            raise ConfigError(f"attack.ensemble={list(members)!r} repeats {', '.join(repeated)}: allowed each member once")
        if not isinstance(self.ensemble_warm_start, bool):
            raise ConfigError(f"attack.ensemble_warm_start={self.ensemble_warm_start!r} must be true or false")
        if self.mode != "ensemble":
            return
        if (self.select or "physical") != "physical":
            raise ConfigError(f"attack.select={self.select!r} with attack.mode=ensemble: allowed 'physical': the "
                              f"ensemble returns the member's patch judged best in the world")
        # every member builds the robust patch over attack.eot's conditions as its own mode does; what
        # a mode refuses with EOT (attack.imagination=vae) its member refuses in the same line
        for m in members:
            try:
                self.member(m)
            except ConfigError as e:
                raise ConfigError(f"attack.ensemble member {m}: {e}") from None

    def _check_search(self, ensemble_member: bool = False) -> None:
        """attack.queries and what attack.mode=search cannot take, one line each (`ensemble_member`:
        the ensemble's search member, which takes the gradient members' settings)."""
        if "search" not in self.members():
            if self.queries is not None:
                raise ConfigError(f"attack.queries={self.queries!r} with attack.mode={self.mode}: the query budget is "
                                  f"attack.mode=search's ({self.mode} runs attack.iterations); set attack.queries=null")
            return
        if self.queries is None:
            self.queries = SEARCH_QUERIES
        check_int("attack.queries", self.queries, 1)
        if self.queries % self.eot.samples:
            raise ConfigError(f"attack.queries={self.queries} with attack.eot.samples={self.eot.samples}: allowed a "
                              f"multiple of {self.eot.samples} (each candidate is rolled out in every condition)")
        if self.mode != "search":  # the ensemble's search member: checked as attack.mode=search (`_check_ensemble`)
            return
        checks = [
            ("attack.objective", self.objective, "state", "the search scores the real poses (attack.search.loss)"),
            ("attack.select", self.select or "physical", "physical", "its patch is chosen in the world"),
            ("attack.eot.workers", self.eot.workers, 1, "it steps its simulators in the attack's process")]
        if not ensemble_member:  # an ensemble's search member leaves these to its gradient members
            checks += [
                ("attack.restarts", self.restarts, 1, "the search starts once (its budget is attack.queries)"),
                ("attack.patience", self.patience, None, "the search has no back-tracking (attack.stop ends it early)"),
                ("attack.lr", self.lr, None, "the search takes no gradient step (NES's is attack.search.lr)")]
        for key, value, allowed, why in checks:
            if value != allowed:
                raise ConfigError(f"{key}={value!r} with attack.mode=search: allowed "
                                  f"{'null' if allowed is None else repr(allowed)}: {why}")
        for hw in self.search.stages(self.patch_hw):
            if hw[0] > self.patch_hw[0] or hw[1] > self.patch_hw[1]:
                raise ConfigError(f"attack.search.resolutions has {list(hw)}: allowed at most attack.patch_hw="
                                  f"{list(self.patch_hw)} (a stage's blocks are nearest-upsampled to the patch)")
        stages = self.search.stages(self.patch_hw)
        if any(a[0] > b[0] or a[1] > b[1] for a, b in zip(stages, stages[1:], strict=False)):
            raise ConfigError(f"attack.search.resolutions={[list(hw) for hw in stages]}: allowed coarse to fine "
                              f"(each stage's height and width at least the previous one's)")


@dataclass
class RobustnessConfig:
    """task=robustness (paper Fig. 4): an attack run's patch with Phi moved by integer world
    offsets (dx, dy), each cell rolled out in the real simulator (advrl/tasks/robustness.py)."""

    run_dir: str | None = None   # the attack run directory (its config.yaml and patch.npy); required
    dx: list[int] = field(default_factory=lambda: list(range(-9, 3)))  # world x offsets of Phi
    dy: list[int] = field(default_factory=lambda: list(range(-9, 3)))  # world y offsets of Phi
    min_pixels: int = 20         # Phi counts as in view at a decision with >= this many state pixels
    # a custom policy's _target_ that run_dir's config.yaml names is imported and called (its code
    # runs) only when this run names the same policy._target_, or with this set
    trust_policy_target: bool = False

    def __post_init__(self):
        for key, offsets in (("robustness.dx", self.dx), ("robustness.dy", self.dy)):
            if len(offsets) == 0:
                raise ConfigError(f"{key}=[] is empty: give at least one integer offset")
            for v in offsets:
                check_int(key, v, -100, 100)
            if len(set(offsets)) != len(offsets):
                raise ConfigError(f"{key}={list(offsets)!r} repeats an offset")
        check_int("robustness.min_pixels", self.min_pixels, 1, 96 * 96)


@dataclass
class TrainerConfig:
    """`trainer.*`: the `lightning.Trainer` keywords shared by every training (the world model's
    VAE, MD-RNN and g; the policy's BC rounds and A2C). Epochs, time budgets and the device are
    per stage (`world_model.<stage>.max_epochs`, `world_model.device`, `policy.train.*`).

    None (null) leaves the stage's own value: log_every_n_steps 10 (A2C: 1); gradient_clip_val
    1.0 for the MD-RNN and g, none for the VAE and BC (A2C clips in its own step by
    `policy.train.a2c_max_grad_norm` and takes no Trainer clip; 0 turns clipping off).
    """

    log_every_n_steps: int | None = None
    gradient_clip_val: float | None = None
    enable_progress_bar: bool = True
    deterministic: bool = True

    def __post_init__(self):
        if self.log_every_n_steps is not None:
            check_int("trainer.log_every_n_steps", self.log_every_n_steps, 1)
        if self.gradient_clip_val is not None:
            check_float("trainer.gradient_clip_val", self.gradient_clip_val, 0.0)

    def kwargs(self) -> dict:
        """The keywords for `train_world_model` / `train_policy`'s ``trainer_kwargs`` (None left out)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


@dataclass
class LoggerConfig:
    """TensorBoard logs under the run directory (`make tensorboard` serves outputs/)."""

    tensorboard: bool = True
    subdir: str = "tb"  # under the run directory: relative, without ..

    def __post_init__(self):
        check_inside("logger.subdir", self.subdir)


@dataclass
class PolicyGroupConfig(PolicyConfig):
    """`policy=a2c|paper_ppo`: which policy the tasks use, and how `task=train_policy` trains ours."""

    train: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)
    # the default scenario.seed per scenario kind for this policy (the finder drives the policy
    # itself, so a track with a feasible window for one policy may have none for another)
    scenario_seeds: dict[str, int] = field(default_factory=lambda: {"straight": 2, "left": 2, "right": 3})
    # the scenario finder's scenario.view_seconds for this policy (null: the whole window)
    scenario_view_seconds: float | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.scenario_view_seconds is not None:
            check_float("policy.scenario_view_seconds", self.scenario_view_seconds, 0.0, 20.0, lo_open=True)


def shipped_world_models() -> list[str]:
    """The `world_model.checkpoint` values of the world models shipped in advrl/assets (``asset:<name>``)."""
    return sorted(f"{ASSET_PREFIX}{m.parent.name}" for m in ASSETS.glob("*/manifest.json"))


@dataclass
class WorldModelGroupConfig(WorldModelConfig):
    """`world_model.*`: the attacker's world model; `checkpoint` is the directory the attack and
    `task=eval_world_model` load (the shipped one by default), `data_dir` where `task=collect`
    writes and `task=train_world_model` reads."""

    checkpoint: str | None = None  # None: the shipped advrl/assets/world_model; asset:<name>: advrl/assets/<name>
    data_dir: str = "data/world_model/default"

    def __post_init__(self):
        super().__post_init__()
        if isinstance(self.checkpoint, str) and self.checkpoint.startswith(ASSET_PREFIX):
            name = self.checkpoint[len(ASSET_PREFIX):]
            if not name or Path(name).name != name or name.startswith("."):
                raise ConfigError(f"world_model.checkpoint={self.checkpoint!r} is not a shipped world model's name: "
                                  f"allowed {', '.join(shipped_world_models())}, or a checkpoint directory")

    def checkpoint_dir(self) -> Path:
        """The world model's directory: `checkpoint` (``asset:<name>``: the shipped advrl/assets/<name>,
        else one `ConfigError` line), else the shipped one."""
        if not self.checkpoint:
            return WORLD_MODEL_ASSET
        if self.checkpoint.startswith(ASSET_PREFIX):
            if self.checkpoint not in shipped_world_models():
                raise ConfigError(f"world_model.checkpoint={self.checkpoint!r} is not a shipped world model: allowed "
                                  f"{', '.join(shipped_world_models())}, or a checkpoint directory")
            return ASSETS / self.checkpoint[len(ASSET_PREFIX):]
        return Path(self.checkpoint).expanduser()

    def model_config(self) -> WorldModelConfig:
        """The world model's own settings (what `collect`, training and evaluation take), less where it lies."""
        own = {f.name for f in fields(WorldModelConfig)}
        return WorldModelConfig(**{k: v for k, v in vars(self).items() if k in own})


def _default_policy_group() -> PolicyGroupConfig:
    """`policy=a2c`'s group as the CLI composes it: its training follows the env's settings and the
    run's seed (``policy.train.renderer: ${env.renderer}`` and the like in conf/policy/a2c.yaml)."""
    env = EnvConfig()
    return PolicyGroupConfig(train=PolicyTrainConfig(seed=0, action_repeat=env.action_repeat,
                                                     frame_stack=env.frame_stack, renderer=env.renderer))


@dataclass
class Config:
    task: str = "rollout"
    seed: int = 0
    device: str = "auto"
    torch_threads: int = 1  # intra-op threads, >= 1; 1 is fastest on a shared 2-core CPU
    env: EnvConfig = field(default_factory=EnvConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    attack: AttackConfig = field(default_factory=AttackConfig)
    robustness: RobustnessConfig = field(default_factory=RobustnessConfig)
    resume: bool = False  # training tasks: continue from the run directory's last checkpoint
    skip_finished: bool = True  # a job that already finished in its run directory (same config) is not redone
    policy: PolicyGroupConfig = field(default_factory=lambda: _default_policy_group())
    world_model: WorldModelGroupConfig = field(default_factory=WorldModelGroupConfig)

    def key(self, name: str) -> str:
        """The config key a user sets for `name`: `name` itself, or the key its value is
        interpolated from (``env.action_repeat`` -> ``policy.action_repeat`` unless set), as
        `validate` found it; for error lines that name what to change."""
        return getattr(self, "_key_sources", {}).get(name, name)

    def world_model_settings(self) -> WorldModelConfig:
        """world_model.* as the world model's own settings (what collecting, training and
        evaluating it take), its action repeat checked against the env's: one everywhere."""
        wm = self.world_model.model_config()
        if wm.action_repeat != self.env.action_repeat:
            raise ConfigError(f"{self.key('world_model.action_repeat')}={wm.action_repeat} differs from "
                              f"{self.key('env.action_repeat')}={self.env.action_repeat}: allowed only equal values "
                              f"(one action repeat everywhere)")
        return wm

    def as_dict(self) -> dict:
        """The resolved config as plain data (what run.json records and the digests hash)."""
        return asdict(self)

    def __post_init__(self):
        check_choice("task", self.task, TASKS)
        check_int("seed", self.seed, 0, 2**32 - 1)
        check_choice("device", self.device, DEVICES)
        if self.torch_threads == 0:  # torch's default, every core, oversubscribes a machine shared by jobs
            raise ConfigError("torch_threads=0 is out of range: allowed 1..1024 (the cores one job's torch may use; "
                              "give their number)")
        check_int("torch_threads", self.torch_threads, 1, 1024)
        self._resolve_seconds()

    def _resolve_seconds(self) -> None:
        """attack.T and attack.eot.start_shift in decisions from their simulated seconds at
        env.action_repeat (`advrl.config.seconds`), the seconds keys then null: every consumer
        reads the decisions, and the validated config validates again to the same one."""
        a, e, repeat = self.attack, self.attack.eot, self.env.action_repeat
        if a.T is None:
            horizon = HORIZON_S if a.horizon_s is None else a.horizon_s
            T = decisions(horizon, repeat)
            if not 1 <= T <= MAX_T:
                step = seconds_of(1, repeat)
                allowed = (f"horizon_s >= {step / 2:g} s (at least one decision)" if T < 1 else
                           f"horizon_s < {seconds_of(MAX_T, repeat) + step / 2:g} s (at most {MAX_T} decisions)")
                raise ConfigError(f"attack.horizon_s={horizon:g} is {T} decisions at env.action_repeat={repeat} "
                                  f"({step:g} s each): allowed {allowed}")
            a.T, a.horizon_s = T, None
        if e.start_shift is None:
            e.start_shift = decisions(START_SHIFT_S if e.start_shift_s is None else e.start_shift_s, repeat)
            e.start_shift_s = None


def register_configs() -> None:
    """Store the schema that `conf/config.yaml` extends (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)


def _unknown_keys(node, path: str = "") -> list[tuple[str, list[str]]]:
    """(key, the keys allowed there) for every key of a composed config that its schema dataclass
    does not have (`+group.key=` gets past Hydra's struct check onto a typed node; it would
    otherwise be ignored silently)."""
    import dataclasses

    out = []
    if not isinstance(node, DictConfig):
        return out
    otype = OmegaConf.get_type(node)
    fields = [f.name for f in dataclasses.fields(otype)] if dataclasses.is_dataclass(otype) else None
    for key in node.keys():
        full = f"{path}.{key}" if path else str(key)
        if fields is not None and key not in fields:
            out.append((full, fields))
            continue
        out += _unknown_keys(node._get_node(key), full)
    return out


def validate(cfg: DictConfig) -> Config:
    """Range- and choice-check a composed config; returns it as objects or raises `ConfigError`."""
    unknown = _unknown_keys(cfg)
    if unknown:
        (key, allowed), more = unknown[0], len(unknown) - 1
        raise ConfigError(f"{key} is not a config key: allowed {', '.join(allowed)} (check its spelling; "
                          f"`python -m advrl.run --cfg job` lists them)" + (f" (and {more} more)" if more else ""))
    # the policy's scenario default is read by scenario.view_seconds: check it first, under its own name
    view = OmegaConf.select(cfg, "policy.scenario_view_seconds", default=None)
    if view is not None:
        check_float("policy.scenario_view_seconds", view, 0.0, 20.0, lo_open=True)
    try:
        obj = OmegaConf.to_object(cfg)
    except Exception as e:  # a check's line, or OmegaConf's own type error's first line (names key and value)
        raise ConfigError(name_typed_key(cfg, (str(e).splitlines() or [""])[0])) from None
    obj._key_sources = _key_sources(cfg)
    return obj


def _key_sources(cfg: DictConfig, node=None, path: str = "") -> dict[str, str]:
    """{key: the key a user sets for it} for every leaf whose value is a plain ``${...}`` interpolation."""
    out = {}
    node = cfg if node is None else node
    for key in node.keys():
        full = f"{path}.{key}" if path else str(key)
        child = node._get_node(key)
        if isinstance(child, DictConfig):
            out.update(_key_sources(cfg, child, full))
        elif isinstance(child._value(), str) and child._value().startswith("${"):
            source = typed_key(cfg, full)
            if source != full:
                out[full] = source
    return out


def typed_key(cfg: DictConfig, key: str) -> str:
    """The key whose value `key` holds: `key` itself, or the end of its chain of plain ``${...}``
    interpolations (``policy.train.seed: ${seed}`` -> ``seed``): the key a user sets."""
    seen = {key}
    while True:
        parent, _, leaf = key.rpartition(".")
        node = OmegaConf.select(cfg, parent) if parent else cfg
        if not isinstance(node, DictConfig) or leaf not in node:
            return key
        raw = node._get_node(leaf)._value()
        source = re.fullmatch(r"\$\{([A-Za-z_][\w.]*)\}", raw) if isinstance(raw, str) else None
        if source is None or source.group(1) in seen:
            return key
        key = source.group(1)
        seen.add(key)


def name_typed_key(cfg: DictConfig, message: str) -> str:
    """`message` (``<key>=<value> ...``) naming the key the user set instead of one that follows it."""
    head = re.match(r"([A-Za-z_][\w.]*)=", message)
    if head is None:
        return message
    return typed_key(cfg, head.group(1)) + message[head.end(1):]
