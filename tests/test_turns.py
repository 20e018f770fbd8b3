"""A query rolled in its image plane against the map (``LocalizerConfig.query_turns``): the
turned image's geometry, the turned descriptors, and an upside-down query localized."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stdloc.cameras import Camera
from stdloc.features.keypoints import describe_turned, turn_image, turn_points
from stdloc.geometry import pose_errors


def _project(camera: Camera, points: np.ndarray) -> np.ndarray:
    """Pixel positions # [N, 2] of world points # [N, 3]."""
    x = points @ camera.w2c[:3, :3].T + camera.w2c[:3, 3]
    uv = x @ camera.K.T
    return uv[:, :2] / uv[:, 2:]


@pytest.mark.parametrize("k", [0, 1, 2, 3, 6])
def test_a_turned_camera_sees_the_points_where_the_turned_image_has_them(k: int) -> None:
    camera = Camera.from_params(300.0, 310.0, 150.3, 110.7, 320, 240)
    points = np.random.default_rng(0).normal(size=(20, 3)) + [0.0, 0.0, 5.0]
    turned = camera.turned(k)
    assert (turned.width, turned.height) == ((240, 320) if k % 2 else (320, 240))
    np.testing.assert_allclose(turned.center, camera.center, atol=1e-12)
    np.testing.assert_allclose(_project(turned, points),
                               turn_points(_project(camera, points), k, 320, 240), atol=1e-9)
    # and the pixels: the value at a pixel centre moves with turn_points
    image = torch.arange(12.0).reshape(3, 4, 1)
    centres = np.array([[0.5, 0.5], [3.5, 0.5], [1.5, 2.5]])
    moved = turn_points(centres, k, 4, 3)
    out = turn_image(image, k)
    assert [out[int(y), int(x), 0].item() for x, y in moved] == [0.0, 3.0, 9.0]


def test_turned_descriptors_of_a_turned_image_are_the_upright_ones() -> None:
    """Describing an upside-down image turned by two quarter turns gives, at the same
    keypoints, the descriptors of the upright image (a size ALIKE needs no padding for)."""
    from stdloc.features import create_extractor

    ext = create_extractor("alike-t")
    upright = torch.rand(96, 128, 3, generator=torch.Generator().manual_seed(1))
    upside_down = turn_image(upright, 2)
    xy = np.array([[10.5, 20.5], [64.0, 48.0], [100.25, 80.75]])
    turned = describe_turned(ext, upside_down, xy, (2,))[2]  # [3, D]
    with torch.no_grad():
        _, describe = ext.sparse_maps(upright.permute(2, 0, 1)[None])
        want = describe(torch.as_tensor(turn_points(xy, 2, 128, 96), dtype=torch.float32))
        _, plain = ext.sparse_maps(upside_down.permute(2, 0, 1)[None])
        unturned = plain(torch.as_tensor(xy, dtype=torch.float32))
    assert torch.all((turned * want).sum(1) > 0.999)
    # the features are not rotation invariant: described as they lie, they differ
    assert float((unturned * want).sum(1).mean()) < 0.9


def test_query_turns_are_checked() -> None:
    from stdloc.localize.config import LocalizerConfig

    assert LocalizerConfig().query_turns == (2,)
    assert LocalizerConfig.from_options({"query_turns": [1, 3]}).query_turns == (1, 3)
    for bad in ([0], [2, 2], [4], [True]):
        with pytest.raises(ValueError, match="query_turns"):
            LocalizerConfig(query_turns=tuple(bad))


def test_an_upside_down_query_is_localized_by_its_turned_descriptors(localizer, queries) -> None:
    """The room's queries turned by 180 degrees (the image and its camera): without
    ``query_turns`` none is localized (the upright features match nothing); with the default
    most are, within 2 cm, by the turned photos and a verification of the turned features.
    An upright query is unchanged by the option."""
    from stdloc.localize import Localizer
    from stdloc.localize.query import load_image

    def with_turns(turns: tuple[int, ...]) -> Localizer:
        return Localizer(localizer.gaussians, localizer.landmarks, localizer.detector,
                         localizer.extractor, localizer.map_longest_edge,
                         dataclasses.replace(localizer.config, query_turns=turns),
                         photos=localizer.photos, camera_extent=localizer.camera_extent,
                         photo_extractor=localizer.photo_extractor)

    plain, turning = with_turns(()), with_turns((2,))
    found = []
    for frame in queries[:6]:
        image, camera = turn_image(load_image(frame.image_path), 2), frame.camera.turned(2)
        assert not plain.localize(image, camera).success or \
            pose_errors(plain.localize(image, camera).w2c, camera.w2c)[1] > 0.05
        result = turning.localize(image, camera)
        if result.success:
            assert result.photo is not None and result.photo.retrieval == "descriptors, turned 2"
            assert result.verification is not None and result.verification.turns == 2
            found.append(pose_errors(result.w2c, camera.w2c)[1])
    assert len(found) >= 4 and max(found) < 0.02, found
    upright = queries[0]
    a = plain.localize(upright.image_path, upright.camera)
    b = turning.localize(upright.image_path, upright.camera)
    assert a.success and b.success and b.verification.turns == 0
    np.testing.assert_array_equal(a.w2c, b.w2c)
