seeds: [10000, 10001, 10002, 10003, 10004, 10005, 10006, 10007, 10008, 10009,
        10010, 10011, 10012, 10013, 10014, 10015, 10016, 10017, 10018, 10019]
success_radius: 3.0   # world units; the road is 13.3 wide
random_patches: 10    # the random baseline: patches uniform in [-eps, eps]
renderer: gymnasium   # the attack's judged evaluation draws the patch on the ground with this renderer: gymnasium (its own pixels) | fast
margin: true          # the margin check: Phi moved a little, the patch a little lighter and darker (metrics.json's margin; false: skipped)
robust:               # the returned patch on held-out conditions drawn from attack.eot's ranges (metrics.json's robust block)
  conditions: 50      # each one physical rollout by eval.renderer (0: none)
  seed: 20220523      # the held-out conditions' seed (the attack's own conditions come from the run's seed)
