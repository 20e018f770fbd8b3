"""``--device``: choice, errors, and the localizer on every available device."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stdloc.cli import main
from stdloc.device import resolve_device
from stdloc.geometry import pose_errors


def test_resolve_device_names() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    for bad in ("gpu", "cuda:", "CPU", "mps:0", ""):
        with pytest.raises(ValueError, match="expected auto, cpu, cuda or cuda:N"):
            resolve_device(bad)


def test_cuda_where_there_is_none_is_a_clear_error(small_map: Path, small_room: Path,
                                                   tmp_path: Path, caplog) -> None:
    name = "cuda:99" if torch.cuda.is_available() else "cuda"
    with pytest.raises(ValueError, match=r"--device cuda.*(no CUDA device|only \d+ CUDA)"):
        resolve_device(name)
    image = next((small_room / "images").iterdir())
    rc = main(["localize", str(small_map), str(image), "--intrinsics", "120,120,80,60",
               "--device", name])
    assert rc == 2 and "--device cuda" in caplog.text
    assert main(["localize", str(small_map), str(image), "--intrinsics", "120,120,80,60",
                 "--device", "tpu"]) == 2
    assert "expected auto, cpu, cuda or cuda:N, got 'tpu'" in caplog.text


def test_localizer_on_each_device(small_map: Path, queries, device: torch.device) -> None:
    from stdloc.localize import Localizer, LocalizerConfig

    # dense_always: the dense stage's rendering runs on the device too, not only the photos
    config = LocalizerConfig.from_options({"iterations": 1, "fine_longest_edge": 320,
                                           "dense_always": True})
    loc = Localizer.from_map(small_map, config, device=device)
    # every component of the localizer lives on the one device
    tensors = {"gaussians": loc.gaussians.means, "landmark features": loc._landmark_features,
               **{f"extractor {n}": p for n, p in loc.extractor.named_parameters()},
               **({f"detector {n}": p for n, p in loc.detector.named_parameters()}
                  if loc.detector is not None else {})}
    assert {n: t.device.type for n, t in tensors.items()} == dict.fromkeys(tensors, device.type)
    for frame in queries[:3]:
        result = loc.localize(frame.image_path, frame.camera)
        assert result.success, result.reason
        rot, trans = pose_errors(result.w2c, frame.camera.w2c)
        assert trans < 0.03 and rot < 1.0
        assert np.isfinite(list(result.timing_ms.values())).all()
        assert result.timing_ms["total"] >= result.timing_ms["rasterization"] > 0
        assert result.photo is not None and result.photo.success, result.photo
        assert result.timing_ms["photo_refinement"] > 0
