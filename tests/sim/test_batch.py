"""What the render stages share: road runs and world poses of a batch."""

import numpy as np

from attclf.road import Road
from attclf.sim.batch import group_roads, road_runs, to_world_many


def test_road_runs_of_a_sorted_batch_and_none_for_an_interleaved_one():
    a, b, c = (Road.straight(100.0 + 10 * k) for k in range(3))
    assert road_runs([a, a, b, c, c, c]) == [(a, 0, 2), (b, 2, 3), (c, 3, 6)]
    assert road_runs([a]) == [(a, 0, 1)]
    assert road_runs([a, b, a]) is None  # a's poses are not one slice
    runs = road_runs([a, b, b])
    assert runs is not None and [(r, lo, hi) for r, lo, hi in runs] == [
        (r, int(idx[0]), int(idx[-1]) + 1) for r, idx in group_roads([a, b, b])]


def test_world_poses_of_a_batch_equal_each_road_alone():
    roads = [Road.random(k) for k in range(3)]
    g = np.random.default_rng(5)
    pick = [roads[k] for k in g.integers(0, 3, 40)]  # interleaved, repeated roads
    s, d, mu = g.uniform(-20, 500, 40), g.uniform(-2, 2, 40), g.uniform(-1, 1, 40)
    many = np.stack(to_world_many(pick, s, d, mu))
    one = np.array([[float(np.ravel(a)[0]) for a in r.to_world_np(s[j:j + 1], d[j:j + 1], mu[j:j + 1])]
                    for j, r in enumerate(pick)]).T
    assert np.array_equal(many, one)  # the same numbers, not just close
    assert len(set(np.round(many[0], 6))) == 40
