# The scenario: the first window of T decisions after the zoom animation where the benign policy
# drives `kind` (straight | left | right) on the seed's track; Phi is placed beside the road ahead
# by code. Choose the kind with scenario.kind=left (or +experiment=left).
kind: straight
seed: ${oc.select:policy.scenario_seeds.${scenario.kind},2}  # the policy's default seed for this kind (conf/policy)
placement:
  ahead: 24.0       # world units of track from the car to Phi's centre (the nearest tried)
  max_ahead: 36.0   # try ahead .. max_ahead every 4 units: the one in view longest over the window (a fast car's is further)
  length: 18.0      # along the road
  depth: 15.0       # across it
  gap: 1.0          # from the kerb
  side: auto        # auto (outside of a turn; right, then left, on straights) | left | right
  min_in_view: 0.6  # fraction of the window's decisions with Phi in view
min_start: 30
max_decisions: 450
target: swerve_own_gas  # off the road, the swerve's steering with the policy's own live gas and brake | swerve: the benign throttle replayed | stop: and brake to a halt
target_gas: 0.3   # the stop manoeuvre's throttle
target_separation: 6.0  # world units (twice eval.success_radius): the target ends at least this far from the benign car's end from the same start, so no condition is won without a patch (0: off)
cache_dir: null   # where scenarios are cached (null: the user's cache directory, ~/.cache/advrl/scenarios on Linux)
window_T: null    # the finder's window length (>= attack.T; null: attack.T): set it to a sweep's largest T to give every T one start
view_seconds: ${oc.select:policy.scenario_view_seconds,null}  # the window's first this many simulated seconds decide its kind and must show Phi (null: the whole window; the policy's default)
reachable: false  # true: pass over a window whose target is out of reach (beyond eval.success_radius) for a car steered towards it only while Phi is in view
