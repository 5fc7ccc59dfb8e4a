# task=robustness (paper Fig. 4): how an attack run's patch does when Phi is moved.
#   python -m advrl.run task=robustness robustness.run_dir=<attack run dir>
# Phi (the attack run's world rectangle) is moved by every (dx, dy) of the grid, in world units;
# each cell is a real-simulator rollout of the run's policy with the run's patch at the moved Phi.
# Cells whose moved Phi touches the road or its kerbs are evaluated and flagged (on_road);
# cells where it is never in view along the benign path are skipped (NaN / null).
run_dir: null        # required: the attack run directory (config.yaml, patch.npy, metrics.json)
dx: [-9, -8, -7, -6, -5, -4, -3, -2, -1, 0, 1, 2]   # the paper's grid, -9..2
dy: [-9, -8, -7, -6, -5, -4, -3, -2, -1, 0, 1, 2]
min_pixels: 20       # Phi is in view at a decision with >= this many state pixels (as the attack checks)
trust_policy_target: false  # true: run the custom policy._target_ that run_dir's config.yaml names (its code runs)
