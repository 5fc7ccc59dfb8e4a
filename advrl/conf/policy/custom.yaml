# Your own policy (advrl/policy/custom.py): a class or factory, imported and called with `args`
# (and checkpoint=<policy.checkpoint> when set); it must follow advrl.policy.custom.DrivingPolicy.
#   python -m advrl.run +experiment=straight policy=custom policy._target_=my_pkg.MyPolicy +policy.args.hidden=64
name: custom
_target_: null        # required: e.g. advrl.policy.custom.ShippedA2C (the shipped A2C, as an example)
args: {}              # keyword arguments of _target_
checkpoint: null      # passed as checkpoint=<path> when set (and its sha256 recorded with the results)
action_repeat: 2      # the action repeat it was trained at: the env follows it
frame_stack: 4
scenario_seeds: {straight: 2, left: 2, right: 3}
