# Eq. 5 / Alg. 1 at the paper's setting. eps bounds the patch's gray level: |value| <= eps in
# the paper's normalised gray (g = luma/128 - 1), the official code's convention.
mode: closed_loop     # closed_loop (Alg. 1: the simulator in the loop) | imagination (unrolled model) | search (gradient-free, in the simulator: no world model, no policy gradient) | digital (the upper bound: a patch per decision pasted into the observed frames) | ensemble (attack.ensemble's methods in turn, the best judged patch returned)
objective: state      # state: the target path through g (ours) | frame: Eq. 5, predicted next frame vs o_target | untargeted: the benign path's deviation maximised (success still the target's)
eps: 0.9
# the horizon, in simulated seconds or in decisions (one of them; both null: horizon_s 1.0):
# T = horizon_s * 50 / env.action_repeat decisions, to the nearest whole one (halves up): 1.0 s is
# T 25 at repeat 2 (our agent), 6 at repeat 8 (the paper's PPO; 6.25), 50 at repeat 1
horizon_s: null       # simulated seconds
T: null               # decisions (the paper's unit; T decisions are T * action_repeat / 50 s)
iterations: 1000
lr: null             # null: the objective's default, 0.005 for frame (the paper's) and 0.1 for state
patch_hw: [25, 30]
init_std: 1.0
pose_gradient: true   # gradient also flows through g into the later car poses
exact_gradient: false # closed loop: the policy always sees the renderer model's frames; true: their own gradient too (about 2x slower), false: the bilinear composite's
view_gradient: false  # closed loop: true: the backward pass also feels how the whole view (road, grass, car, dashboard) moves with g's car states (the differentiable renderer's derivative, through every decision: the policy's T calls one after another, slower; the values stay the simulator's) | false: the frames' background is a constant (needs pose_gradient)
patience: null        # iterations without a new best loss, then back to the best patch with lr * lr_decay (null: plain Adam, the paper's)
lr_decay: 0.5         # down to 1/16 of lr
restarts: 1           # starting patches, each explore * iterations / restarts plain Adam iterations; the rest goes on from the best (1: one start)
explore: 0.4          # the fraction of the iterations the starts share (I 1000: 4 x 100, then 600 from the best)
select: null          # the patch returned: physical (every select_every iterations the period's best patch is drawn into the world and judged by eval.renderer; the best judged one) | loss (the best optimised loss) | model (imagination: judged as physical is, on the unrolled model's validation rows, no simulator; with attack.eot its attack.eot.validation conditions every validate_every); null: physical in closed_loop, loss in imagination
select_every: 10
log_every: 10
save_every: 50
resume: true
stop:                   # end before attack.iterations (both null: run them all, the paper's setting)
  after_success: null   # once this many physical checks in a row (select_every apart) succeeded with the margin
  margin: 0.8           # a check counts when the car ends within eval.success_radius * margin of the target
  patience: null        # after this many iterations without a new best loss
eot:                    # expectation over transformation: the loss is the mean over conditions the patch will meet
  samples: 1            # K conditions per iteration (1: off, the paper's single nominal condition)
  along: 0.5            # world units: Phi shifted in +-along along the road ...
  across: 0.5           # ... and +-across across it (draws that touch the road are drawn again)
  rotation: 5.0         # degrees: Phi rotated about its centre in +-rotation
  # the window entered up to this long earlier or later, in whole decisions: simulated seconds
  # (start_shift_s, null: 0.04 s, the nearest whole number of decisions, halves up: 1 at repeat 2, 0 at
  # repeat 8) or decisions (start_shift), one of them
  start_shift_s: null
  start_shift: null
  start_noise: 0.1      # std of the noise on the benign steering and gas over the start_noise_s before the start
  start_noise_s: 0.4    # simulated seconds, the nearest whole number of decisions (halves up): 10 at repeat 2, 3 at 8
  gain: 0.03            # the patch's luminance scaled by 1 +- gain (printing, lighting)
  offset: 3.0           # gray levels added in +-offset
  starts: 16            # start states the training conditions draw from (built once per run), K different ones per iteration: >= samples
  validation: 8         # conditions the returned patch is chosen on (the nominal one and 7 drawn)
  validate_every: 50    # iterations between validation checks (each rolls out every validation condition)
  nominal: false        # true: each iteration's first condition the nominal one (the scenario's start, Phi, the patch as optimised: what the benchmark judges), the other samples - 1 drawn from the rest of the pool
  workers: 1            # processes stepping an iteration's K simulators (1: the attack's own; the same numbers)
queries: null         # attack.mode=search (and the ensemble's search): its budget in rollouts of the window (one patch in one condition each; null: 2000), a multiple of eot.samples
search:               # attack.mode=search (advrl/attack/search.py): each step rolls `population` candidates out together on env.renderer
  method: square      # square (random blocks of the patch set to +-eps, kept when the loss drops) | nes (antithetic NES, rank-normalised, Adam)
  loss: final         # a rollout's score: final (its final distance to the target) | path (1/T sum ||xy_t - xy*_t||^2 on the real poses)
  population: 8       # candidate patches per step (one policy batch per decision)
  resolutions: null   # the stages' block grids [[h, w], ...], coarse to fine, each an equal share of the queries (null: attack.patch_hw alone)
  square_size: 0.5    # square: the share of a stage's blocks the first squares cover (halved on the Square attack's schedule)
  sigma: 0.2          # nes: the perturbations' std (normalised gray)
  lr: 0.1             # nes: Adam's step
ensemble: [closed_loop, search]  # attack.mode=ensemble: its members in the order they run (closed_loop, search, imagination; at least two), each on its own budget (attack.iterations; the search attack.queries)
ensemble_warm_start: true         # each member after the first starts from the best patch judged so far (false: from the initial patch)
ensemble_iterations:              # a gradient member's own budget where it differs from attack.iterations (null: attack.iterations)
  closed_loop: null
  imagination: null
imagination: render   # attack.mode=imagination's unrolled model: render (the policy sees the differentiable renderer's frames of g's states: no simulator, no VAE) | vae (the world model's decoded frames, the paper's world model)
view:                 # imagination=render: the ground its renderer draws (advrl/attack/unrolled.py)
  map: rasterised     # rasterised (the track's polygons) | learned (the attacker's map: the recorded drives' frames back-projected to the ground)
  texels_per_unit: 4.0  # the map's resolution, texels per world unit (4: frames as close to gymnasium's as at 8, a quarter of the texels)
  rollouts: 32        # learned: recorded drives of the window it is built from (the benign one, the rest with steering noise; fewer leave the attacked car's view uncovered)
  score: false        # true: the reward digits follow the score along the unroll (the time penalty, the tiles its wheels reach; advrl/envs/score.py); false: the start's held
