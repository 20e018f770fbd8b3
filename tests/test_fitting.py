"""Fitting sanity check: the native renderer's gradients are good enough to optimise a map.

Gaussians initialised from the synthetic room's surface points and optimised on RGB L1 for a
few hundred CPU steps must reach >= 24 dB PSNR on held-out query views at 160x120. With no
densification the point count bounds the detail, so the room is sampled with 100k points
(measured: 24.9 dB mean over the 20 queries after 400 steps).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image

from stdloc.data.synthetic import SyntheticConfig, generate, load_synthetic
from stdloc.gaussians import FeatureGaussians
from stdloc.render import render


def _load_rgb(path) -> torch.Tensor:
    return torch.from_numpy(np.asarray(Image.open(path).convert("RGB"), np.float32) / 255.0)


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(-10 * torch.log10(torch.mean((a - b) ** 2)))


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    config = SyntheticConfig(width=160, height=120, num_points=100_000)
    root = generate(tmp_path_factory.mktemp("room"), config)
    return load_synthetic(root)


def test_rgb_fit_reaches_24db_on_queries(room):
    train, test = room.split("train"), room.split("test")
    images = {f.name: _load_rgb(f.image_path) for f in train + test}
    gs = FeatureGaussians.from_point_cloud(room.points, feature_dim=0, sh_degree=0, seed=0,
                                           init_opacity=0.5)
    gs.requires_grad_(True)
    extent = float(np.linalg.norm(room.points.xyz.max(0) - room.points.xyz.min(0)))
    steps = 400
    opt = torch.optim.Adam([
        {"params": [gs.means], "lr": 1.6e-4 * extent},
        {"params": [gs.sh], "lr": 2e-2},
        {"params": [gs.opacity_logits], "lr": 5e-2},
        {"params": [gs.log_scales], "lr": 1e-2},
        {"params": [gs.quats], "lr": 1e-3},
    ], eps=1e-15)
    decay = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.1 ** (s / steps))
    order = torch.randperm(len(train) * 5, generator=torch.Generator().manual_seed(0))
    for step in range(steps):
        frame = train[int(order[step % len(order)]) % len(train)]
        out = render(gs, frame.camera, backend="cpu", render_features=False)
        loss = (out.rgb - images[frame.name]).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        decay.step()
    assert math.isfinite(float(loss.detach()))
    with torch.no_grad():
        psnrs = [_psnr(render(gs, f.camera, render_features=False).rgb.clamp(0, 1),
                       images[f.name]) for f in test]
    assert min(psnrs) > 22.0, psnrs
    assert float(np.mean(psnrs)) >= 24.0, psnrs
