import numpy as np

from advrl.envs.wrappers import make_agent_env
from advrl.policy.expert import PurePursuitExpert


def test_expert_follows_the_track():
    env = make_agent_env(2, "gymnasium")
    env.reset(seed=10_000)
    base = env.unwrapped
    expert = PurePursuitExpert()
    total = 0.0
    for _ in range(100):  # 200 frames, 4 simulated seconds
        base.skip_next_render()  # the expert does not look at the image
        a = expert.act(env)
        assert a.shape == (3,) and -1 <= a[0] <= 1 and 0 <= a[1] <= 1 and 0 <= a[2] <= 1
        _, r, term, trunc, info = env.step(a)
        total += r
        assert not (term or trunc)
    env.close()
    state = info["car_state"]
    nearest = min(np.hypot(t[2] - state.x, t[3] - state.y) for t in base.track)
    assert nearest < 5.0  # on the road (half width 6.7)
    assert base.tile_visited_count > 0.12 * len(base.track)
    assert total > 100


def test_expert_is_deterministic_per_state():
    env = make_agent_env(2, "gymnasium")
    env.reset(seed=3)
    a1 = PurePursuitExpert().act(env)
    a2 = PurePursuitExpert().act(env)
    np.testing.assert_array_equal(a1, a2)
    env.close()
