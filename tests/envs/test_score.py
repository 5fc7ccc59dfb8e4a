"""advrl.envs.score: the dashboard's score followed from car states, against the world's own."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from advrl.config.schema import EnvConfig
from advrl.envs.score import FRAME_PENALTY, Score, wheel_centres
from advrl.envs.window import EpisodeWindow


def test_the_wheels_are_gymnasiums_wheel_positions_turned_with_the_heading():
    w = wheel_centres(np.array([[10.0, 20.0, 0.0], [0.0, 0.0, np.pi / 2]]))
    assert np.allclose(w[0], [[8.9, 21.6], [11.1, 21.6], [8.9, 18.36], [11.1, 18.36]])
    # heading pi/2 turns the car's +y (its front) to -x
    assert np.allclose(w[1, 0], [-1.6, -1.1]) and np.allclose(w[1, 3], [1.64, 1.1])


def test_a_decision_costs_its_frames_and_pays_each_new_tile_once():
    tiles = np.array([[[0, 0], [4, 0], [4, 4], [0, 4]], [[0, 4], [4, 4], [4, 8], [0, 8]]], dtype=np.float64)
    s = Score(50.0, np.array([True, False]), tiles, frames=2)
    at = np.array([2.0, 1.8, 0.0])  # wheels from y 0.16 to 3.4: the first tile only (already visited)
    s1 = s.advance(at, at)
    assert s1.value == pytest.approx(50.0 - 2 * FRAME_PENALTY) and not s1.visited[1]
    ahead = np.array([2.0, 4.5, 0.0])  # the front wheels on the second tile
    s2 = s1.advance(ahead, ahead)
    assert s2.value == pytest.approx(s1.value - 2 * FRAME_PENALTY + 500.0) and s2.visited.all()
    assert s2.advance(ahead, ahead).value == pytest.approx(s2.value - 2 * FRAME_PENALTY)  # paid once


@pytest.fixture(scope="module")
def drive():
    """Our agent's own drive of seed 2's track from reset: (the window's base env at each decision's
    end: the world's score, the car states), 40 decisions past a start 60 decisions in."""
    import advrl

    cfg = advrl.compose()
    policy = advrl.load_policy(cfg)
    w = EpisodeWindow(2, np.zeros((0, 3), np.float32), EnvConfig(action_repeat=2, renderer="fast"))
    stack, _ = w.reset()
    for _ in range(60):
        with torch.no_grad():
            a = policy.act(torch.as_tensor(stack)[None])[0].numpy()
        stack, *_ = w.step(a)
    start = Score.start(w.base, 2)
    states, world = [w.car_state().as_array()], []
    for _ in range(40):
        with torch.no_grad():
            a = policy.act(torch.as_tensor(stack)[None])[0].numpy()
        stack, *_ = w.step(a)
        states.append(w.car_state().as_array())
        world.append(float(w.base.reward))
    w.close()
    return start, np.array(states), np.array(world)


def test_along_a_drive_the_score_is_the_worlds_to_the_tile(drive):
    start, states, world = drive
    s, ours = start, []
    for before, after in zip(states[:-1], states[1:], strict=True):
        s = s.advance(before, after)
        ours.append(s.value)
    tiles = np.round((np.array(ours) - world) / start.per_tile)
    assert world[-1] - world[0] > 2 * start.per_tile, "the drive visits new tiles"
    # off by a tile at most, and then only for a decision or two (a contact one frame apart)
    assert np.abs(tiles).max() <= 1 and (tiles == 0).mean() >= 0.9, tiles
