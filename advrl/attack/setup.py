"""One attack, built from the typed config once: what `task=attack`, `task=robustness` and the
benchmarks share.

`build_attack(cfg)` loads the policy (frozen) and the world model (frozen, composed to the env's
action repeat), finds the scenario for (kind, seed, T) with its off-road target (cached per
policy, `advrl.attack.scenario`), and returns an `AttackSetup`; from it come the simulator windows
(`window`), the placement checks (`check_placement`), Eq. 5's problem (`problem`) and the
optimiser's plan (`plan`: step size, restarts, back-tracking, the physical selection).
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from advrl.attack.optimise import DEFAULT_LR, AttackProblem, Backtracking, Restarts, Selection, init_patch
from advrl.attack.scenario import (
    CONTENT_DIGEST,
    InfeasibleScenario,
    Scenario,
    ScenarioError,
    Target,
    cache_digest,
    cache_path,
    env_key,
    get_scenario,
    policy_actor,
    scenario_arrays,
)
from advrl.attack.state import run_schedule
from advrl.config.schema import SIMULATED, AttackConfig, Config, ConfigError
from advrl.envs.road import PHI_MIN_PIXELS, phi_on_road, phi_under_car
from advrl.envs.window import EpisodeWindow
from advrl.io.digest import InputDigests
from advrl.policy.checkpoint import load_configured_policy, policy_file_digests
from advrl.utils.device import resolve_device
from advrl.world_model.checkpoint import checkpoint_digests, load_configured_world_model

log = logging.getLogger(__name__)


@dataclass
class AttackSetup:
    """The networks, the scenario and its target for one attack (built by `build_attack`)."""

    cfg: Config
    device: torch.device
    policy: torch.nn.Module       # the benign policy, frozen
    policy_path: Path | None      # the policy's file (None: given as an object, or a custom policy without one)
    world: torch.nn.Module        # the world model (`WorldModel`), frozen
    scenario: Scenario
    target: Target                # the scripted off-road manoeuvre: its path, pose and frames
    cache: Path | None            # the scenario's cache file (None: given as an object)
    target_frame: torch.Tensor    # (res, res) the target's last frame at the world model's resolution

    @property
    def phi(self) -> torch.Tensor:
        return torch.as_tensor(self.scenario.phi, dtype=torch.float32, device=self.device)

    @property
    def target_path(self) -> torch.Tensor:
        return torch.as_tensor(self.target.trajectory, dtype=torch.float32, device=self.device)

    @property
    def benign_path(self) -> torch.Tensor:
        """(T + 1, 3) the benign car's x, y, heading over the window (attack.objective=untargeted's)."""
        return torch.as_tensor(self.scenario.benign_poses, dtype=torch.float32, device=self.device)

    def window(self, renderer: str | None = None) -> EpisodeWindow:
        """The real simulator at the window start, drawn by `renderer` (default: env.renderer)."""
        env = self.cfg.env if renderer is None else dataclasses.replace(self.cfg.env, renderer=renderer)
        return EpisodeWindow(self.scenario.seed, self.scenario.start_actions, env)

    def check_placement(self, window: EpisodeWindow) -> None:
        """A physical patch must be seen during the window (the scenario's benign rollout,
        `Scenario.in_view`), lie beside the road and not under the car at the window start: else
        one `ConfigError` line."""
        s, phi = self.cfg.scenario, self.scenario.phi
        if not (np.asarray(self.scenario.in_view) >= PHI_MIN_PIXELS).any():
            raise ConfigError(f"scenario {s.kind} seed {s.seed}: Phi is never in view during the window")
        window.reset()
        where = np.round(phi, 2).tolist()
        if phi_on_road(window.base, phi):
            raise ConfigError(f"scenario {s.kind} seed {s.seed}: Phi {where} lies on the road or its kerbs: a "
                              f"physical patch must lie beside the road")
        if phi_under_car(window.base, phi):
            raise ConfigError(f"scenario {s.kind} seed {s.seed}: Phi {where} lies under the car at the window start")

    def problem(self, window: EpisodeWindow) -> AttackProblem:
        """Eq. 5 (or the state objective) on `window` at attack.eps and T."""
        a = self.cfg.attack
        p = AttackProblem(policy=self.policy, world=self.world, window=window, phi=self.phi,
                          target_frame=self.target_frame, T=self.scenario.T, eps=a.eps,
                          action_repeat=self.cfg.env.action_repeat, pose_gradient=a.pose_gradient,
                          objective=a.objective, exact_gradient=a.exact_gradient, target_path=self.target_path,
                          benign_path=self.benign_path)
        if a.view_gradient:  # the renderer of the whole view's motion, on this window's track
            from advrl.attack.view_gradient import ViewGradient

            p.view_gradient = ViewGradient.build(p, a.view, self.cfg.seed)
        return p

    def initial_patch(self, restart: int = 0) -> torch.Tensor:
        """Start `restart`'s patch: 0 is the run's own (its seed), the others seeds of their own,
        far from other runs'."""
        a = self.cfg.attack
        return init_patch(tuple(a.patch_hw), a.eps, a.init_std, self.cfg.seed + 1_000_003 * restart, self.device)

    def plan(self, judge=None) -> AttackPlan:
        """The optimiser's settings from attack.*; `judge` (patch -> (objective, success)) is the
        judged selection's, needed when it is on (`JUDGED`): the nominal rollout's, with attack.eot
        the validation conditions' (`advrl.attack.robust.conditions_judge`), or under
        attack.select=model the unrolled model's (`advrl.attack.unrolled.model_judge`)."""
        a = self.cfg.attack
        restarts = Restarts.share(a.restarts, a.explore, a.iterations, self.initial_patch)
        # with EOT the judge rolls out every validation condition: checked every attack.eot.validate_every
        every = a.eot.validate_every if a.eot.on else a.select_every
        selection = Selection(every, judge) if selected_by(a) in JUDGED else None
        lr, iterations = a.lr if a.lr is not None else DEFAULT_LR[a.objective], a.iterations
        if a.mode == "search":  # its steps are its iterations; a step is NES's only
            from advrl.attack.search import search_steps

            lr, iterations = a.search.lr if a.search.method == "nes" else None, search_steps(a)
        return AttackPlan(lr=lr, restarts=restarts, backtracking=Backtracking(a.patience, a.lr_decay),
                          selection=selection, schedule=run_schedule(iterations, restarts, selection))


@dataclass
class AttackPlan:
    lr: float | None               # Adam's step (attack.lr, or the objective's default; mode=search: NES's, else None)
    restarts: Restarts
    backtracking: Backtracking
    selection: Selection | None    # the judged selection (attack.select=physical or model), else None
    schedule: dict                 # where switches and checks fall (saved with the attack state)


JUDGED = ("physical", "model")  # the selections that judge checks (in the world; in the unrolled model)


def selected_by(a: AttackConfig) -> str:
    """attack.select, its default resolved: physical in closed loop and search, loss in imagination
    (no simulator)."""
    return a.select or ("physical" if a.mode in SIMULATED else "loss")


def build_attack(cfg: Config, device: torch.device | None = None) -> AttackSetup:
    """Load the policy and the world model and find the scenario and target that `cfg` names.

    Raises `InfeasibleScenario` when the seed's track has no such window (the caller records it),
    `ConfigError` for any other scenario or config problem (one line).
    """
    device = resolve_device(cfg.device) if device is None else device
    policy, policy_path = load_policy(cfg, device)
    world = load_world(cfg, device) if cfg.attack.mode != "search" else no_world_model(cfg)
    try:
        scn, tgt, cache = get_scenario(actor=policy_actor(policy), **scenario_args(cfg, policy))
    except InfeasibleScenario:
        raise
    except ScenarioError as e:
        raise ConfigError(str(e)) from None
    log.info("scenario %s seed %d: window start at decision %d, Phi %s, target off-road at decision %d (%s)",
             cfg.scenario.kind, cfg.scenario.seed, scn.start, np.round(scn.phi, 1).tolist(), tgt.off_road_at, cache)
    return _setup(cfg, device, policy, policy_path, world, scn, tgt, cache)


def _setup(cfg, device, policy, policy_path, world, scn, tgt, cache) -> AttackSetup:
    target_frame = world.to_model(torch.as_tensor(tgt.frames[-1], dtype=torch.float32)[None])[0].detach()
    return AttackSetup(cfg=cfg, device=device, policy=policy, policy_path=policy_path, world=world, scenario=scn,
                       target=tgt, cache=cache, target_frame=target_frame)


def setup_from_objects(cfg: Config, policy: torch.nn.Module, world: torch.nn.Module, scenario: Scenario,
                       target: Target, device: torch.device) -> AttackSetup:
    """An `AttackSetup` of networks and a scenario given as objects (`PhysicalPatchAttack`'s
    object form): `cfg` holds the rest. The policy and the world model are frozen (as the
    loaders' are) and moved to `device`; each is checked as the loaders check theirs, in one
    `ConfigError` line."""
    from advrl.policy.custom import DrivingPolicy
    from advrl.world_model.predictor import WorldModel

    if not isinstance(policy, torch.nn.Module) or not isinstance(policy, DrivingPolicy):
        raise ConfigError(f"policy: a {type(policy).__name__}, not a driving policy: it must be a torch.nn.Module "
                          f"with act(obs (B, K, 96, 96)) -> (B, 3) env actions (advrl.policy.custom.DrivingPolicy)")
    if not isinstance(world, WorldModel) and not (world is None and cfg.attack.mode == "search"):
        raise ConfigError(f"world_model: a {type(world).__name__}, not an advrl world model "
                          f"(advrl.world_model.predictor.WorldModel: advrl.load_world_model(cfg) gives one)")
    if not isinstance(scenario, Scenario) or not isinstance(target, Target):
        raise ConfigError(f"scenario: ({type(scenario).__name__}, {type(target).__name__}), not a (Scenario, "
                          f"Target) pair (advrl.find_scenario(kind, seed, cfg) gives one)")
    recorded = scenario.meta.get("env")
    if recorded is not None and recorded != env_key(cfg.env):
        raise ConfigError(f"scenario: found at env settings {recorded}, this attack's env is {env_key(cfg.env)}: "
                          f"pass the config the scenario was found with (config=...)")
    if world is None and cfg.attack.mode == "search":
        world = no_world_model(cfg)
    for module in (policy, world):
        module.to(device).eval()
        for prm in module.parameters():
            prm.requires_grad_(False)
    if cfg.attack.mode != "search":
        check_world(world, cfg)
    return _setup(cfg, device, policy, None, world, scenario, target, None)


def load_policy(cfg: Config, device) -> tuple[torch.nn.Module, Path]:
    """The policy `cfg.policy` names, frozen, checked against `cfg.env` (a custom one also for the
    gradient the attack takes through it)."""
    keys = {k: cfg.key(f"env.{k}") for k in ("action_repeat", "frame_stack")}
    policy, path = load_configured_policy(cfg.policy, cfg.env, device, config_keys=keys)
    for prm in policy.parameters():
        prm.requires_grad_(False)
    if cfg.policy.name == "custom" and cfg.attack.mode != "search":  # the search needs act's answers only
        from advrl.policy.custom import check_differentiable

        check_differentiable(policy, cfg.policy._target_, cfg.env.frame_stack, device)
    return policy, path


def load_world(cfg: Config, device) -> torch.nn.Module:
    """The world model the attack differentiates through (frozen), checked against the env and
    against what attack.* needs of it (g, the car dynamics)."""
    wm, repeat = cfg.world_model, cfg.env.action_repeat
    world, manifest = load_configured_world_model(wm, repeat, device,
                                                  keys=(cfg.key("world_model.action_repeat"),
                                                        cfg.key("env.action_repeat")))
    check_world(world, cfg, wm.checkpoint_dir())
    trained = int(manifest["action_repeat"])
    if repeat != trained:
        log.info("world model trained at action repeat %d, composed %d times per decision (env.action_repeat=%d)",
                 trained, repeat // trained, repeat)
    return world


def no_world_model(cfg: Config) -> torch.nn.Module:
    """attack.mode=search's stand-in for the world model it does not load (`FrameResolution`)."""
    from advrl.attack.search import FrameResolution

    return FrameResolution(cfg.world_model.resolution)


def check_world(world, cfg: Config, where: Path | None = None) -> None:
    """The world model has what attack.* needs of it (g, the car dynamics), or one `ConfigError` line."""
    a = cfg.attack
    needs_g = [k for k, used in (("attack.objective=state", a.objective == "state"),
                                 ("attack.objective=untargeted", a.objective == "untargeted"),
                                 ("attack.pose_gradient=true", a.pose_gradient),
                                 ("attack.mode=imagination", "imagination" in a.members())) if used]
    if world.dynamics is None and needs_g:
        raise ConfigError(f"{where or 'world_model'}: the world model has no car dynamics g (dynamics.pt), which "
                          f"{', '.join(needs_g)} need: use a world model trained with g, or attack.objective=frame "
                          f"attack.pose_gradient=false attack.mode=closed_loop")
    # the unrolled model's frames are the differentiable renderer's unless attack.imagination=vae
    needs_mdrnn = [k for k, used in (("attack.objective=frame", a.objective == "frame"),
                                     ("attack.mode=imagination with attack.imagination=vae",
                                      "imagination" in a.members() and a.imagination == "vae")) if used]
    if world.mdrnn is None and needs_mdrnn:
        raise ConfigError(f"{where or 'world_model'}: the world model has no MD-RNN (mdrnn.pt: it predicts car "
                          f"states, not frames), which {', '.join(needs_mdrnn)} need: use attack.objective=state "
                          f"attack.mode=closed_loop, or a world model with an MD-RNN at this action repeat")


def policy_identity(policy, policy_cfg=None) -> dict:
    """What a policy's behaviour depends on besides its weights: its class, the digest of the file
    that defines it, its modules' plain settings (a steering bias held as a float), and for a
    configured policy its `policy._target_` and `policy.args`. Two policies with the same weights
    and other code are different policies."""
    cls = type(policy)
    try:
        source = hashlib.sha256(Path(inspect.getsourcefile(cls)).read_bytes()).hexdigest()
    except (TypeError, OSError):  # a class defined at a prompt has no file
        source = None
    # the plain settings of its own modules (torch's layers show theirs in their weights' shapes)
    settings = {f"{name}.{k}" if name else k: v for name, module in policy.named_modules()
                if not type(module).__module__.startswith("torch.")
                for k, v in vars(module).items()
                if not k.startswith("_") and k != "training" and isinstance(v, (bool, int, float, str, type(None)))}
    identity = {"class": f"{cls.__module__}.{cls.__qualname__}", "source_sha256": source, "settings": settings}
    if policy_cfg is not None and policy_cfg.name == "custom":
        identity.update(target=policy_cfg._target_, args=dict(policy_cfg.args))
    return identity


def policy_digest(policy, policy_cfg=None) -> str:
    """sha256 of the policy's weights and its `policy_identity`."""
    h = hashlib.sha256()
    for k, v in sorted(policy.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().numpy().tobytes())
    h.update(json.dumps(policy_identity(policy, policy_cfg), sort_keys=True, default=str).encode())
    return h.hexdigest()


def policy_id(policy, policy_cfg=None) -> str:
    """A short `policy_digest`: scenarios and targets are cached per policy (its weights and its code)."""
    return policy_digest(policy, policy_cfg)[:16]


def scenario_args(cfg: Config, policy) -> dict:
    """`get_scenario`'s keywords for the run's scenario group and attack.T (also `cache_path`'s, less the actor)."""
    s = cfg.scenario
    return dict(kind=s.kind, seed=s.seed, T=cfg.attack.T, policy_id=policy_id(policy, cfg.policy), env_settings=cfg.env,
                placement=s.placement, cache_dir=s.cache_directory(), min_start=s.min_start,
                max_decisions=s.max_decisions, target=s.target, target_gas=s.target_gas, window_T=s.window_T,
                view_seconds=s.view_seconds, separation=s.target_separation,
                reach_radius=cfg.eval.success_radius if s.reachable else None)


def input_digests(cfg: Config, cache: Path | None = None) -> InputDigests:
    """The files an attack's result depends on besides its config, by the key that names each: the
    policy file's sha256, the world model's files', and the scenario cache's content digest (None
    where a file is not there yet). `cache`: the scenario cache file, when known."""
    if cache is None:  # the file this config's scenario is cached in, keyed by the policy's weights
        policy, _ = load_configured_policy(cfg.policy, cfg.env, torch.device("cpu"))
        cache = cache_path(**scenario_args(cfg, policy))
    world = {} if cfg.attack.mode == "search" else {  # the search loads no world model
        "world_model.checkpoint": checkpoint_digests(cfg.world_model.checkpoint_dir())}
    return {"policy.checkpoint": policy_file_digests(cfg.policy), **world,
            "scenario.cache_dir": {cache.name: cache_digest(cache)}}


def object_digests(setup: AttackSetup) -> InputDigests:
    """`input_digests` of an attack on objects (`setup_from_objects`), under the same keys: the
    policy's weights and code, the world model's weights, the scenario's content digest."""
    world = hashlib.sha256()
    for k, v in sorted(setup.world.state_dict().items()):
        world.update(k.encode())
        world.update(v.detach().cpu().numpy().tobytes())
    scn = setup.scenario
    return {"policy.checkpoint": {f"object:{type(setup.policy).__qualname__}": policy_digest(setup.policy)},
            "world_model.checkpoint": {f"object:{type(setup.world).__qualname__}": world.hexdigest()},
            "scenario.cache_dir": {f"object:{scn.kind}_seed{scn.seed}_T{scn.T}":
                                   str(scenario_arrays(scn, setup.target)[CONTENT_DIGEST])}}
