seeds: [10000, 10001, 10002, 10003, 10004, 10005, 10006, 10007, 10008, 10009,
        10010, 10011, 10012, 10013, 10014, 10015, 10016, 10017, 10018, 10019]
success_radius: 3.0   # world units; the road is 13.3 wide
random_patches: 10    # the random baseline: patches uniform in [-eps, eps]
renderer: gymnasium   # the attack's judged evaluation draws the patch on the ground with this renderer: gymnasium (its own pixels) | fast
