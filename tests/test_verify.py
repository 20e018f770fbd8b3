"""Pose verification, initial points, the object scene and the bounded dense resolution."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from stdloc.data import load_dataset
from stdloc.data.frames import PointCloud, Scene
from stdloc.geometry import perturb_pose
from stdloc.localize import Localizer, LocalizerConfig
from stdloc.localize.verify import VerifyConfig, texture_mask, verify_pose
from stdloc.mapping.initialize import dataset_points, initial_points


def test_texture_mask_finds_texture_only_where_it_is() -> None:
    img = torch.full((40, 60, 3), 0.5)
    img[:, 30:] = torch.rand(40, 30, 3, generator=torch.Generator().manual_seed(0))
    mask = texture_mask(img, (40, 60), 0.02)
    assert not mask[:, :25].any()
    assert mask[:, 33:].all()
    small = texture_mask(img, (10, 15), 0.02)  # at a coarser feature-map size
    assert small.shape == (10, 15) and not small[:, :6].any() and small[:, 9:].all()


def _query(localizer: Localizer, frame):
    from stdloc.localize.localizer import load_image

    img = load_image(frame.image_path)
    desc, _, cam = localizer.query_features(img, frame.camera, None)
    return img, desc, cam


def test_true_pose_is_accepted_and_wrong_poses_are_not(localizer: Localizer, queries) -> None:
    frame = queries[3]
    img, desc, cam = _query(localizer, frame)
    stride = localizer.extractor.stride
    good = verify_pose(localizer.gaussians, desc, stride, img, cam, frame.camera.w2c)
    assert good.accepted and good.margin > 0.2 and good.confidence > 0.9, good
    assert good.coverage > 0.9
    rng = np.random.default_rng(0)
    for t, r in ((0.0, 25.0), (0.6, 0.0), (0.4, 15.0)):
        wrong = perturb_pose(frame.camera.w2c, t, r, rng)
        bad = verify_pose(localizer.gaussians, desc, stride, img, cam, wrong)
        assert not bad.accepted and bad.margin < good.margin - 0.1, (t, r, bad)
        assert bad.reason and bad.confidence < 0.5
    blank = torch.full_like(img, 0.4)
    desc_b, _, _ = localizer.query_features(blank, frame.camera, None)
    none = verify_pose(localizer.gaussians, desc_b, stride, blank, cam, frame.camera.w2c)
    assert not none.accepted and "no texture" in none.reason


def test_disabled_verification_keeps_the_papers_rule(small_map: Path, queries) -> None:
    loc = Localizer.from_map(small_map, LocalizerConfig(dense=None,
                                                         verify=VerifyConfig(enabled=False)))
    r = loc.localize(queries[0].image_path, queries[0].camera)
    assert r.success and r.verification is None and r.confidence == 1.0
    assert "verification" not in r.to_dict() and r.timing_ms["verification"] == 0.0


def test_fine_resolution_is_bounded_by_the_map(small_map: Path, queries) -> None:
    """A query 4x the map's size is matched at ``max_fine_factor`` (1.0) times the map's
    side, not at its own."""
    from conftest import SMALL_ROOM
    from stdloc.data.synthetic import SyntheticRoom

    frame = queries[0]
    big = frame.camera.rescaled(4 * frame.camera.width, 4 * frame.camera.height)
    rgb, _ = SyntheticRoom.from_config(SMALL_ROOM).render(big)
    loc = Localizer.from_map(small_map, LocalizerConfig(photos=None))  # the dense stage runs
    r = loc.localize(rgb, big)
    assert r.success
    assert r.dense is not None and r.dense.matches is not None
    assert loc.config.max_fine_factor == 1.0
    side = round(loc.config.max_fine_factor * loc.map_longest_edge)
    fine = loc.dense_camera(big)
    assert max(fine.width, fine.height) == side == 160
    assert np.all(r.dense.matches.query_uv <= (fine.width, fine.height)), "above the map's side"
    assert r.dense.matches.query_uv[:, 0].max() > 0.75 * fine.width  # and it used the width


def test_initial_points_methods(tiny_synthetic_dataset: Path, tmp_path: Path) -> None:
    scene = load_dataset(tiny_synthetic_dataset)
    pts, rec = initial_points(scene, "auto", tmp_path)
    assert rec == {"method": "dataset", "num_points": len(scene.points)} and pts is scene.points
    rand, rec = initial_points(scene, "random", tmp_path, seed=3, num_random=500)
    assert rec["method"] == "random" and len(rand) == 500
    again, _ = initial_points(scene, "random", tmp_path, seed=3, num_random=500)
    assert np.array_equal(rand.xyz, again.xyz)
    bare = Scene(scene.root, scene.frames, PointCloud(np.zeros((0, 3)), np.zeros((0, 3))),
                 {"points": "random"})
    assert dataset_points(bare) is None
    with pytest.raises(ValueError, match="has no point cloud"):
        initial_points(bare, "dataset", tmp_path)
    with pytest.raises(ValueError, match="unknown init method 'sfm'"):
        initial_points(scene, "sfm", tmp_path)


def test_initial_triangulation_takes_the_mapping_settings(tiny_synthetic_dataset: Path,
                                                          tmp_path: Path) -> None:
    """GaussianTrainConfig.init_max_num_features / init_max_image_size reach the initial
    triangulation: fewer SIFT features per image, fewer points."""
    from stdloc.mapping.config import get_preset

    scene = load_dataset(tiny_synthetic_dataset)
    pts, rec = initial_points(scene, "triangulate", tmp_path / "default", progress=False)
    assert rec["method"] == "triangulate" and len(pts) >= 50  # measured 56 points
    # 24 features per image leave too few points: the setting reached the triangulation
    with pytest.raises(ValueError, match=r"points triangulated \(min_num_points=50|no image "
                                         r"pair kept"):
        initial_points(scene, "triangulate", tmp_path / "few", progress=False,
                       triangulation={"max_num_features": 24})
    with pytest.raises(ValueError, match="init_max_num_features=10"):
        get_preset("cpu-quick", init_max_num_features=10)
    # the field defaults are TriangulationConfig's (config.py does not import pycolmap)
    from stdloc.mapping.config import GaussianTrainConfig
    from stdloc.mapping.triangulate import TriangulationConfig

    base, tri = GaussianTrainConfig(), TriangulationConfig()
    assert (base.init_max_image_size, base.init_max_num_features) == (tri.max_image_size,
                                                                      tri.max_num_features)


def test_object_scene_reads_as_blender_on_white(tmp_path: Path) -> None:
    from stdloc.data.formats import load_dataset
    from stdloc.data.synthetic_object import (
        ObjectSceneConfig,
        generate_object_scene,
        object_radius,
    )
    from stdloc.mapping.config import get_preset

    cfg = ObjectSceneConfig(width=80, height=60, num_train=6, num_test=2)
    root = generate_object_scene(tmp_path / "obj", cfg, progress=False)
    scene = load_dataset(root, cache_dir=tmp_path / "cache")
    assert scene.info["format"] == "blender" and scene.info["background"] == [1.0, 1.0, 1.0]
    assert len(scene.split("train")) == 6 and len(scene.split("test")) == 2
    assert dataset_points(scene) is None  # the Blender layout has no points: triangulate
    from PIL import Image

    with Image.open(root / "train" / "r_0.png") as im:
        rgba = np.asarray(im)
    with Image.open(scene.split("train")[0].image_path) as im:
        rgb = np.asarray(im.convert("RGB"))
    silhouette = rgba[..., 3] > 0
    assert 0.05 < silhouette.mean() < 0.6
    assert (rgb[~silhouette] == 255).all()  # composited on white
    assert math.isclose(object_radius(), 0.5 * np.linalg.norm([0.78, 0.4, 0.62]))
    cfg_bg = get_preset("cpu-quick").with_scene_background(scene.info["background"])
    assert cfg_bg.background == (1.0, 1.0, 1.0)
    assert get_preset("cpu-quick").with_scene_background(None).background == (0.0, 0.0, 0.0)
    assert get_preset("cpu-quick", background=(0.2, 0.2, 0.2)).with_scene_background(
        [1, 1, 1]).background == (0.2, 0.2, 0.2)
