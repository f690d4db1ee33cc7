"""Perception frames (attclf.data.perception): labels, resumption, lane records, reading, errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from attclf.commands.generate import main, parse_config
from attclf.data import SequenceDataset
from attclf.data.config import PerceptionDataConfig, perception_tiny_preset
from attclf.data.perception import (
    LANE_FIELDS,
    dataset_kind,
    generate_perception,
    lane_visibility,
    load_frames,
    render_chunk,
    scene_lane,
)
from attclf.data.schema import chunk_name, split_of
from attclf.sim.core import cached_road
from attclf.sim.render import Renderer
from attclf.sim.scene import draw_scene


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> PerceptionDataConfig:
    cfg = dataclasses.replace(perception_tiny_preset(), output=str(tmp_path_factory.mktemp("p") / "frames"),
                              progress=False)
    generate_perception(cfg)
    return cfg


def test_labels_are_the_rendered_poses(tiny):
    cfg = tiny
    with h5py.File(Path(cfg.output) / chunk_name(0)) as f:
        state, image = f["state"][()], f["image"][()]
        assert not f["valid"][()].any() and np.isnan(f["control"][()]).all()
        seed = int(f["episodes/seed"][0])
    assert state.shape == (2 * cfg.frames_per_road, 6)
    assert np.abs(state[:, 1]).max() <= cfg.d_max and np.abs(state[:, 2]).max() <= cfg.mu_max
    assert (state[:, 3] >= cfg.v_range[0]).all() and (state[:, 3] <= cfg.v_range[1]).all()
    # The first frame is the render of the first pose on the first road's own road and scene.
    road = cached_road(seed, cfg.env_config().road)
    np.testing.assert_allclose(state[0, 5], road.kappa_np(state[0, 0]), rtol=1e-5, atol=1e-7)
    scene = draw_scene(seed, road, cfg.env_config().scene, heading=float(road.centerline_np(state[0, 0])[2]))
    img = Renderer(cfg.env_config().camera).render([road], [scene], state[:1, 0], state[:1, 1], state[:1, 2])
    np.testing.assert_array_equal(image[0], img[0].numpy().transpose(2, 0, 1))
    # Poses differ between frames: the images do too.
    assert not np.array_equal(image[0], image[1])


def test_resume_rewrites_a_lost_chunk_identically(tiny, tmp_path):
    cfg = dataclasses.replace(tiny, output=str(tmp_path / "again"))
    generate_perception(cfg)
    lost = Path(cfg.output) / chunk_name(1)
    lost.unlink()
    summary = generate_perception(cfg)
    assert summary.chunks_done_before == 1 and summary.chunks_new == 1
    with h5py.File(lost) as a, h5py.File(Path(tiny.output) / chunk_name(1)) as b:
        for key in ("image", "state", *LANE_FIELDS):
            np.testing.assert_array_equal(a[key][()], b[key][()])


def test_another_config_in_the_folder_is_an_error(tiny):
    from attclf.data.schema import DatasetError

    with pytest.raises(DatasetError, match="another config"):
        generate_perception(dataclasses.replace(tiny, d_max=0.5))


def test_lane_visibility_from_the_scene_parameters():
    base = {"edge_alpha": 0.0, "center_alpha": 0.0, "shoulder_rgb": (0.3, 0.3, 0.3), "asphalt_rgb": (0.3, 0.3, 0.3)}
    assert lane_visibility(base) == {"visible": False, "edge_line": False, "center_line": False,
                                     "shoulder_contrast": False}
    assert lane_visibility({**base, "edge_alpha": 0.5})["visible"]
    assert lane_visibility({**base, "center_alpha": 0.2})["center_line"]
    only_shoulder = lane_visibility({**base, "shoulder_rgb": (0.6, 0.5, 0.4)})
    assert only_shoulder["shoulder_contrast"] and not only_shoulder["visible"]
    # A stored scene record (JSON, as bytes or str) reads as its values do.
    record = json.dumps({**base, "edge_alpha": 0.5})
    assert scene_lane(record) == scene_lane(record.encode()) == lane_visibility({**base, "edge_alpha": 0.5})


def test_lane_records_match_each_roads_scene(tiny):
    arrays = render_chunk(tiny, 0)
    scenes = [json.loads(s) for s in arrays["episodes/scene"]]
    per_frame = np.repeat([lane_visibility(s)["visible"] for s in scenes], tiny.frames_per_road)
    np.testing.assert_array_equal(arrays["lane/visible"], per_frame)


def test_p_unmarked_renders_roads_without_lines_and_zero_keeps_the_identity(tiny):
    from attclf.data.folder import dataset_identity, stored_config

    bare = dataclasses.replace(tiny, p_unmarked=1.0)
    arrays = render_chunk(bare, 0)
    assert not arrays["lane/visible"].any()
    scenes = [json.loads(s) for s in arrays["episodes/scene"]]
    assert all(s["edge_alpha"] == 0.0 and s["center_alpha"] == 0.0 for s in scenes)
    # The poses and the rest of each scene are the drawn ones.
    plain = render_chunk(tiny, 0)
    np.testing.assert_array_equal(arrays["state"], plain["state"])
    assert [json.loads(s)["asphalt_rgb"] for s in plain["episodes/scene"]] == [s["asphalt_rgb"] for s in scenes]
    # Off, the field is not stored: the frames' identity is that of a config without it.
    assert "p_unmarked" not in stored_config(tiny) and stored_config(bare)["p_unmarked"] == 1.0
    assert dataset_identity(bare)["config_hash"] != dataset_identity(tiny)["config_hash"]
    with pytest.raises(ValueError, match="p_unmarked"):
        dataclasses.replace(tiny, p_unmarked=1.5)


def test_load_frames_keeps_the_splits_apart(tiny):
    every = load_frames(tiny.output, "all")
    assert len(every) == tiny.roads * tiny.frames_per_road and every.image.dtype.is_floating_point is False
    seeds = {r: tiny.seed + r for r in range(tiny.roads)}
    for split in ("train", "val", "test"):
        want = sum(split_of(s, tiny.split) == split for s in seeds.values()) * tiny.frames_per_road
        if want == 0:
            continue
        part = load_frames(tiny.output, split)
        assert len(part) == want
        assert {split_of(seeds[int(r)], tiny.split) for r in part.road} == {split}
    assert dataset_kind(tiny.output) == "perception"
    # The expert data's reader reads the frames too (single-frame windows).
    assert len(SequenceDataset(tiny.output, split="all", seq_len=1)) == len(every)


def test_cli_kind_and_bad_values(tmp_path, capsys):
    cfg = parse_config(["--kind", "perception", "--preset", "tiny", "--d-max", "1.0"])
    assert isinstance(cfg, PerceptionDataConfig) and cfg.d_max == 1.0 and cfg.roads == perception_tiny_preset().roads
    out = tmp_path / "bad"
    assert main(["--kind", "perception", "--preset", "tiny", "--output", str(out), "--d-max", "9"]) == 2
    assert "d_max" in capsys.readouterr().err and not out.exists()
