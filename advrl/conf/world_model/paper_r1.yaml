# world_model=paper_r1: the world model of the paper's own setting (+experiment=paper, the paper's
# PPO at action repeat 1): g trained at repeat 1 (one decision = one physics frame) and the shipped
# VAE, no MD-RNN (the shipped one steps two frames, and one decision of it cannot be halved): it
# serves the closed-loop state objective (attack.objective=state), not attack.objective=frame or
# attack.mode=imagination. How it was made, its data and its held-out errors:
# advrl/assets/world_model_paper_r1/manifest.json. Re-make it with
#   advrl task=collect policy=paper_ppo env.action_repeat=1 world_model=paper_r1
#   python -m advrl.experiments.train_g --out <dir> --horizons 25,50 policy=paper_ppo env.action_repeat=1 world_model=paper_r1
defaults:
  - default
  - _self_

action_repeat: 1
checkpoint: asset:world_model_paper_r1
data_dir: data/world_model/paper_r1

collect:
  rollouts: 200           # tracks 20000-20199, plus the shipped model's held-out tracks
  extra_seeds: [20270,20271,20272,20273,20274,20275,20276,20277,20278,20279,20280,20281,20282,20283,20284,20285,20286,20287,20288,20289,20290,20291,20292,20293,20294,20295,20296,20297,20298,20299]
  decisions: 400          # 8 s, as the shipped model's 200 at repeat 2
  burn_in: 50             # the camera's zoom-in, the first simulated second
  noise_rho: 0.707        # per frame: 0.5 over two frames, the shipped data's correlation per 0.04 s
  renderer: fast

dynamics:
  horizon: 20             # open-loop frames in the loss (0.4 s, as the shipped g's 10 decisions)
  max_minutes: 10.0

data:
  val_seeds: [20270,20271,20272,20273,20274,20275,20276,20277,20278,20279,20280,20281,20282,20283,20284,20285,20286,20287,20288,20289,20290,20291,20292,20293,20294,20295,20296,20297,20298,20299]   # held out: the shipped model's held-out tracks

eval:
  dynamics_horizon: 25    # 0.5 s: the paper's window
