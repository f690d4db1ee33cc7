"""What the render stages share: road runs of a batch."""

from attclf.road import Road
from attclf.sim.batch import group_roads, road_runs


def test_road_runs_of_a_sorted_batch_and_none_for_an_interleaved_one():
    a, b, c = (Road.straight(100.0 + 10 * k) for k in range(3))
    assert road_runs([a, a, b, c, c, c]) == [(a, 0, 2), (b, 2, 3), (c, 3, 6)]
    assert road_runs([a]) == [(a, 0, 1)]
    assert road_runs([a, b, a]) is None  # a's poses are not one slice
    runs = road_runs([a, b, b])
    assert runs is not None and [(r, lo, hi) for r, lo, hi in runs] == [
        (r, int(idx[0]), int(idx[-1]) + 1) for r, idx in group_roads([a, b, b])]
