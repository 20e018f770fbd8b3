"""The photos' keypoint budget (``strong_score``): a fixed count, plus the strong keypoints past
it where an image holds many."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stdloc.features.keypoints import KeypointBudget, detect_and_describe, keypoint_budget
from stdloc.localize.photos import PhotoConfig
from stdloc.mapping.photos import PhotoStageConfig


@pytest.fixture(scope="module")
def extractor():
    from stdloc.features import create_extractor

    return create_extractor("alike-t")


def _image(seed: int = 3) -> torch.Tensor:
    """Random texture: many keypoints, with scores spread over [0, 1]. # [192, 256, 3]"""
    return torch.rand(192, 256, 3, generator=torch.Generator().manual_seed(seed))


def test_no_budget_keeps_the_fixed_count(extractor) -> None:
    plain = detect_and_describe(extractor, _image(), 64)
    assert len(plain) == 64
    assert np.all(np.diff(plain.scores) <= 0)


def test_a_budget_adds_the_strong_keypoints_past_the_count_and_keeps_the_first(extractor) -> None:
    everything = detect_and_describe(extractor, _image(), 100_000)
    threshold = float(np.quantile(everything.scores, 0.5))
    strong = int((everything.scores >= threshold).sum())
    fixed = 32
    assert strong > fixed + 10  # the image has many strong keypoints
    got = detect_and_describe(extractor, _image(), fixed,
                              budget=KeypointBudget(threshold, 100_000))
    assert len(got) == strong
    np.testing.assert_allclose(got.xy[:fixed], everything.xy[:fixed])
    capped = detect_and_describe(extractor, _image(), fixed,
                                 budget=KeypointBudget(threshold, fixed + 5))
    assert len(capped) == fixed + 5
    # a score no keypoint reaches: the fixed count, as without a budget
    none = detect_and_describe(extractor, _image(), fixed, budget=KeypointBudget(1.01, 8192))
    np.testing.assert_allclose(none.xy, everything.xy[:fixed])


def test_the_photo_configs_give_the_budget_and_check_it() -> None:
    assert keypoint_budget(None, 8192) is None
    for config in (PhotoConfig, PhotoStageConfig):
        assert config().strong_score is None
        made = config(strong_score=0.2, strong_max_keypoints=4096)
        assert keypoint_budget(made.strong_score,
                               made.strong_max_keypoints) == KeypointBudget(0.2, 4096)
        with pytest.raises(ValueError, match="strong_score"):
            config(strong_score=1.5)
        with pytest.raises(ValueError, match="strong_max_keypoints"):
            config(strong_max_keypoints=2)
