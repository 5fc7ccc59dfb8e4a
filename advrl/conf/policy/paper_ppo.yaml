# The paper's released PPO agent (a Beta actor-critic, not the A2C the paper names), from outside
# the project: see shared/external/README.md. Schema: advrl.policy.config.PolicyConfig.
name: paper_ppo
# null: $ADVRL_PAPER_PPO, else ../shared/external/ppo_carracing_xtma.pkl beside the checkout advrl
# runs from (an editable install), else beside the current directory (advrl/utils/install.py)
checkpoint: null
arch: paper_beta_cnn
action_repeat: 8  # it was trained at 8; it can be evaluated at others on purpose
frame_stack: 4
# float64 = the official code's rgb2gray (np.dot in float64, then .float()); with torch at 2 threads
# it reproduces the README's 888, 662, 917, 889, 910 on seeds 7001-7005 exactly.
eval_gray_dtype: float64
# scenario.seed defaults per kind: the paper's 2 / 2 / 3 where the finder has a window at its
# action repeat 8, else the first seed that has one (seed 2: no on-road straight window and, at
# repeat 8, no left turn; seed 3 no right turn)
scenario_seeds: {straight: 4, left: 0, right: 4}
# At its action repeat 8 the default horizon (attack.horizon_s 1.0) is T 6 decisions (0.96 s); T
# given in decisions lasts 8 / 50 s each (T 25: 4 s, longer than a turn lasts or a patch beside the
# road stays in view, ~0.8 s at its speed): the finder judges the window's kind and Phi's time in
# view over its first second (as long as the whole window at repeat 2).
scenario_view_seconds: 1.0
