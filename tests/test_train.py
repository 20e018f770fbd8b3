"""Tests of Feature Gaussian training: losses, configs, densification, schedules, the stage.

Training runs use the tiny synthetic room (80x60, 16 train + 6 test views, 3000 points) and a
dozen steps, so the whole module stays well under two minutes on two cores.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage
import torch

from stdloc.cameras import Camera
from stdloc.data.frames import PointCloud
from stdloc.data.synthetic import load_synthetic
from stdloc.features import DenseExtractor, create_extractor
from stdloc.features.base import match_feature_resolution
from stdloc.gaussians import FeatureGaussians, load_ply
from stdloc.mapdir import CACHE_DIR, CHECKPOINTS_DIR, GAUSSIANS_PLY, MAP_JSON, MapFormatError
from stdloc.mapdir import load_map as load_map_dir
from stdloc.mapping import densify as densify_mod
from stdloc.mapping import gaussians_record as result_mod
from stdloc.mapping.config import (
    PRESETS,
    GaussianTrainConfig,
    available_presets,
    get_preset,
)
from stdloc.mapping.densify import (
    PARAM_NAMES,
    DensifyStats,
    TrainableGaussians,
    densify_and_prune,
    reset_opacity,
    split_gaussians,
)
from stdloc.mapping.losses import (
    dssim_loss,
    feature_cosine,
    feature_gs_loss,
    gaussian_window,
    l1_loss,
    psnr,
    ssim,
)
from stdloc.mapping.train import (
    camera_extent,
    coarse_view,
    compute_feature_targets,
    learning_rates,
    load_views,
    train_gaussians,
    train_gaussians_from_dir,
)
from stdloc.mapping.views import (
    FeatureTargets,
    check_memory,
    mapping_memory,
    target_sizes,
)

# -- fixtures ---------------------------------------------------------------------------------


def _weights_dir() -> Path:
    env = os.environ.get("STDLOC_WEIGHTS_DIR", "").strip()
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "weights"


@pytest.fixture(scope="module")
def alike_t() -> DenseExtractor:
    """Pretrained ALIKE-T from the shared weights."""
    path = _weights_dir() / "alike-t.pth"
    if not path.is_file():
        pytest.fail(f"alike-t weights missing: {path}; set STDLOC_WEIGHTS_DIR")
    return create_extractor("alike-t", weights=path)


def tiny_config(**overrides) -> GaussianTrainConfig:
    """cpu-quick shrunk to 12 steps on the native 80x60 images.

    Densification at steps 4 and 8 (window [4, 11)), opacity reset at 8, SH degree +1 every
    4 steps, a checkpoint every 5 steps, every step at the full 80x60 (no coarse steps).
    """
    base = dict(steps=12, longest_edge=None, sh_degree=1, sh_increase_every=4, densify_from=4,
                densify_interval=4, densify_until=11, opacity_reset_interval=8,
                checkpoint_every=5, log_every=4, coarse_until=0)
    return get_preset("cpu-quick", **{**base, **overrides})


@pytest.fixture(scope="module")
def reference_map(tiny_synthetic_dataset: Path, tmp_path_factory: pytest.TempPathFactory,
                  alike_t: DenseExtractor) -> Path:
    """An uninterrupted tiny run (its feature cache kept for the other runs)."""
    out = tmp_path_factory.mktemp("reference") / "map"
    train_gaussians(load_synthetic(tiny_synthetic_dataset), out, tiny_config(),
                    extractor=alike_t, progress=False, keep_feature_cache=True)
    return out


@pytest.fixture
def map_dir(reference_map: Path, tmp_path: Path) -> Path:
    """A fresh map directory whose feature cache is pre-filled from the reference run.

    The cached maps equal freshly extracted ones (float16 either way, see
    test_feature_targets_are_cached_on_disk), so this only saves the extraction time.
    """
    out = tmp_path / "map"
    shutil.copytree(reference_map / CACHE_DIR, out / CACHE_DIR)
    return out


def _ply_bytes(map_dir: Path) -> bytes:
    return (map_dir / GAUSSIANS_PLY).read_bytes()


# -- losses -----------------------------------------------------------------------------------


def _reference_ssim(x: np.ndarray, y: np.ndarray) -> float:
    """SSIM with scipy correlation and zero padding (independent of conv2d). x, y [H, W, C]"""
    w = gaussian_window(11, 1.5, dtype=torch.float64).numpy()

    def blur(a: np.ndarray) -> np.ndarray:
        return np.stack([scipy.ndimage.correlate(a[..., c], w, mode="constant", cval=0.0)
                         for c in range(a.shape[-1])], -1)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    m = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(m.mean())


def test_ssim_of_identical_images_is_one() -> None:
    img = torch.rand(20, 24, 3, generator=torch.Generator().manual_seed(0))
    assert float(ssim(img, img)) == pytest.approx(1.0, abs=1e-6)
    assert float(dssim_loss(img, img)) == pytest.approx(0.0, abs=1e-6)


def test_ssim_matches_an_independent_reference() -> None:
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(17, 23, 3, generator=gen, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(17, 23, 3, generator=gen, dtype=torch.float64)).clamp(0, 1)
    assert float(ssim(x, y)) == pytest.approx(_reference_ssim(x.numpy(), y.numpy()), abs=1e-10)


def test_ssim_of_constant_images_has_the_closed_form_in_the_interior() -> None:
    # far from the zero-padded border, SSIM of constants a, b is (2ab + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.3, 0.6, 0.01**2
    x, y = torch.full((200, 200, 1), a, dtype=torch.float64), torch.full((200, 200, 1), b,
                                                                          dtype=torch.float64)
    inner = (2 * a * b + c1) / (a * a + b * b + c1)
    # the border ring (5 px) is 1 - (190/200)^2 of the pixels; SSIM there lies in (0, 1]
    value = float(ssim(x, y))
    assert inner * (190 / 200) ** 2 < value < inner * (190 / 200) ** 2 + (1 - 0.95**2)
    assert _reference_ssim(x.numpy(), y.numpy()) == pytest.approx(value, abs=1e-12)


def test_ssim_is_differentiable() -> None:
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(7, 8, 1, generator=gen, dtype=torch.float64, requires_grad=True)
    y = torch.rand(7, 8, 1, generator=gen, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: ssim(t, y, window_size=5), (x,), fast_mode=True)


def test_l1_and_psnr_known_values() -> None:
    a = torch.zeros(4, 5, 3)
    b = torch.full((4, 5, 3), 0.1)
    assert float(l1_loss(a, b)) == pytest.approx(0.1)
    assert float(psnr(a, b)) == pytest.approx(20.0, abs=1e-4)  # MSE 0.01
    assert math.isinf(float(psnr(a, a)))
    with pytest.raises(ValueError, match="shapes differ"):
        l1_loss(a, b[:2])


def test_l1_loss_gradients_equal_autograds() -> None:
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(6, 7, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(6, 7, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    ours = torch.autograd.grad(3.0 * l1_loss(a, b), (a, b))
    ref = torch.autograd.grad(3.0 * (a - b).abs().mean(), (a, b))
    assert all(torch.equal(x, y) for x, y in zip(ours, ref, strict=True))
    assert torch.autograd.gradcheck(l1_loss, (a, b), eps=1e-6, atol=1e-8)
    (only_pred,) = torch.autograd.grad(l1_loss(a, b.detach()), (a,))
    assert torch.allclose(only_pred, ours[0] / 3.0, rtol=1e-15, atol=0)


def test_feature_gs_loss_is_the_papers_combination() -> None:
    gen = torch.Generator().manual_seed(3)
    rgb, gt = torch.rand(16, 16, 3, generator=gen), torch.rand(16, 16, 3, generator=gen)
    f = torch.nn.functional.normalize(torch.randn(16, 16, 8, generator=gen), dim=-1)
    ft = torch.nn.functional.normalize(torch.randn(16, 16, 8, generator=gen), dim=-1)
    terms = feature_gs_loss(rgb, gt, f, ft)
    l1, ds, lf = float(l1_loss(rgb, gt)), 1 - float(ssim(rgb, gt)), float(l1_loss(f, ft))
    assert float(terms.total) == pytest.approx(1.0 * (0.8 * l1 + 0.2 * ds) + 1.0 * lf, rel=1e-6)
    assert float(terms.feature) == pytest.approx(lf)
    weighted = feature_gs_loss(rgb, gt, f, ft, lambda_dssim=0.5, rgb_weight=2.0,
                               feature_weight=0.0)
    assert float(weighted.total) == pytest.approx(2.0 * (0.5 * l1 + 0.5 * ds), rel=1e-6)


def test_match_feature_resolution_stride_one_is_identity_and_stride_two_box_averages() -> None:
    f = torch.nn.functional.normalize(torch.randn(5, 7, 4), dim=-1)
    assert match_feature_resolution(f, 1, (5, 7)) is f
    out = match_feature_resolution(f, 2, (3, 4))
    assert out.shape == (3, 4, 4)
    expected = torch.nn.functional.normalize(f[:2, :2].reshape(-1, 4).mean(0), dim=0)
    torch.testing.assert_close(out[0, 0], expected)
    # the partial bottom-right cell averages the single pixel it holds
    torch.testing.assert_close(out[2, 3], f[4, 6])
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(3, 4))
    with pytest.raises(ValueError, match="stride-2"):
        match_feature_resolution(f, 2, (2, 4))


def test_feature_cosine_masked_and_all() -> None:
    a = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])  # [1, 2, 2]
    b = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    assert feature_cosine(a, b) == pytest.approx(0.5)
    assert feature_cosine(a, b, torch.tensor([[True, False]])) == pytest.approx(1.0)
    assert math.isnan(feature_cosine(a, b, torch.zeros(1, 2, dtype=torch.bool)))


# -- configs ----------------------------------------------------------------------------------


def test_presets_and_paper_values() -> None:
    assert set(available_presets()) >= {"paper", "cpu-quick"}
    paper = get_preset("paper")
    assert (paper.steps, paper.densify_from, paper.densify_until, paper.densify_interval) == (
        30_000, 500, 15_000, 100)
    assert (paper.opacity_reset_interval, paper.sh_increase_every) == (3000, 1000)
    assert paper.feature_lr == 1e-3 and paper.lambda_dssim == 0.2
    assert (paper.rgb_weight, paper.feature_weight) == (1.0, 1.0)
    assert paper.position_lr(1) == pytest.approx(1.6e-4, rel=1e-3)
    assert paper.position_lr(30_000) == pytest.approx(1.6e-6)
    assert paper.position_lr(15_000) == pytest.approx(1.6e-5)  # log-linear midpoint
    assert paper.position_lr(1, spatial_scale=2.0) == pytest.approx(2 * paper.position_lr(1))
    assert paper.sh_rest_lr == pytest.approx(paper.sh_dc_lr / 20)
    assert paper.densify_grad_threshold == 2e-4 and paper.percent_dense == 0.01
    assert paper.coarse_until == 0  # 3DGS: every step at the working resolution
    from stdloc.mapping.pipeline import get_map_preset

    # the paper trains its scene-specific detector; the CPU presets build none
    assert get_map_preset("paper").detector.enabled
    assert not get_map_preset("cpu-quick").detector.enabled
    quick = get_preset("cpu-quick")
    assert (quick.steps, quick.coarse_until, quick.coarse_factor) == (1000, 650, 2)
    assert quick.resolution_divisor(649) == 2 and quick.resolution_divisor(650) == 1


def test_a_record_older_than_a_field_counts_it_as_its_default() -> None:
    """A map or checkpoint written before ``coarse_until`` existed trained every step at
    full size: it matches a config with the field's default (0), and only that one."""
    from stdloc.mapping.checkpoint import config_mismatch

    full_size = get_preset("cpu-quick", coarse_until=0)
    saved = {k: v for k, v in full_size.to_dict().items()
             if k not in ("coarse_until", "coarse_factor")}
    assert config_mismatch(saved, full_size) == []
    assert config_mismatch(saved, get_preset("cpu-quick")) == ["coarse_until: 0 vs 650"]


def test_get_preset_overrides_and_errors() -> None:
    cfg = get_preset("cpu-quick", steps=7, seed=3)
    assert (cfg.steps, cfg.seed) == (7, 3)
    assert PRESETS["cpu-quick"].steps != 7  # the preset itself is untouched
    with pytest.raises(ValueError, match="valid presets: paper, cpu-quick"):
        get_preset("fast")
    with pytest.raises(ValueError, match=r"\['stepz'\]; valid keys: \[.*'seed'.*'steps'"):
        get_preset("paper", stepz=1)
    with pytest.raises(ValueError, match="steps=0"):
        get_preset("paper", steps=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.steps = 3  # type: ignore[misc]


def test_config_dict_and_json_round_trip() -> None:
    cfg = get_preset("cpu-quick", background=(1.0, 0.5, 0.0), max_screen_size=20.0)
    assert GaussianTrainConfig.from_dict(cfg.to_dict()) == cfg
    assert GaussianTrainConfig.from_json(cfg.to_json()) == cfg
    assert json.loads(cfg.to_json())["background"] == [1.0, 0.5, 0.0]
    with pytest.raises(ValueError, match=r"unknown GaussianTrainConfig keys \['bogus'\]"):
        GaussianTrainConfig.from_dict({**cfg.to_dict(), "bogus": 1})


def test_densify_schedule_boundaries() -> None:
    cfg = get_preset("paper")  # from 500, every 100, until 15000 (exclusive)
    densify = [s for s in range(0, 30_001) if cfg.is_densify_step(s)]
    assert densify[0] == 500 and densify[1] == 600 and densify[-1] == 14_900
    assert not cfg.is_densify_step(499) and not cfg.is_densify_step(550)
    assert not cfg.is_densify_step(15_000) and not cfg.is_densify_step(15_100)
    assert cfg.gathers_densify_stats(14_999) and not cfg.gathers_densify_stats(15_000)
    off = get_preset("paper", densify_from=450, densify_interval=100)
    assert off.is_densify_step(450) and off.is_densify_step(550) and not off.is_densify_step(500)


def test_opacity_reset_and_sh_schedule_boundaries() -> None:
    cfg = get_preset("paper")
    resets = [s for s in range(0, 30_001) if cfg.is_opacity_reset_step(s)]
    assert resets == [3000, 6000, 9000, 12_000]  # not at 0, not at 15000 (= densify_until)
    assert not cfg.prunes_big(3000) and cfg.prunes_big(3001)
    assert [cfg.active_sh_degree(s) for s in (1, 999, 1000, 1999, 2000, 3000, 9000)] == [
        0, 0, 1, 1, 2, 3, 3]
    assert not get_preset("paper", opacity_reset_interval=0).is_opacity_reset_step(3000)


# -- densification on a hand-made set ---------------------------------------------------------


def _hand_made(n_extra_dims: int = 4) -> FeatureGaussians:
    """Six Gaussians: 0 small+hot, 1 large+hot, 2 transparent, 3 small cold, 4 large cold,
    5 never visible. Features are one-hot-ish so their identity can be followed."""
    n = 6
    log_scales = torch.log(torch.tensor([0.005, 0.5, 0.005, 0.005, 0.5, 0.005]))[:, None]
    opac = torch.tensor([0.5, 0.5, 0.001, 0.5, 0.5, 0.5])
    sh = torch.zeros(n, 4, 3)
    sh[:, 0, 0] = torch.arange(n, dtype=torch.float32)
    sh[:, 1:, 1] = 10.0 + torch.arange(n, dtype=torch.float32)[:, None]
    quats = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2, -0.1, 0.3]]).repeat(n, 1))
    return FeatureGaussians(
        means=torch.arange(n * 3, dtype=torch.float32).reshape(n, 3),
        quats=quats,
        log_scales=log_scales.repeat(1, 3),
        opacity_logits=torch.log(opac / (1 - opac)),
        sh=sh,
        features=torch.eye(n, n_extra_dims + 2)[:, : n_extra_dims + 2] + 0.01,
    )


def _model_with_moments(g: FeatureGaussians) -> TrainableGaussians:
    """A TrainableGaussians after one Adam step (so every moment tensor exists)."""
    model = TrainableGaussians(g, {name: 1e-3 for name in PARAM_NAMES})
    for i, p in enumerate(model.params.values()):
        p.grad = torch.full_like(p, 0.1 * (i + 1))
    model.optimizer.step()
    model.optimizer.zero_grad(set_to_none=True)
    return model


def _stats(n: int, width: int = 80, height: int = 60) -> DensifyStats:
    stats = DensifyStats.zeros(n)
    grad = torch.zeros(n, 2)
    grad[0, 0] = grad[1, 1] = 1e-4  # NDC: 1e-4 * 40 = 4e-3 and 1e-4 * 30 = 3e-3 >> 2e-4
    grad[3, 0] = grad[4, 0] = 1e-7  # NDC 4e-6: cold
    visible = torch.tensor([True, True, True, True, True, False])
    stats.accumulate(grad, torch.full((n,), 3, dtype=torch.int32), visible, width, height)
    return stats


def _check_optimizer_consistent(model: TrainableGaussians) -> None:
    for group in model.optimizer.param_groups:
        (p,) = group["params"]
        assert p is model.params[group["name"]]
        state = model.optimizer.state[p]
        assert state["exp_avg"].shape == p.shape and state["exp_avg_sq"].shape == p.shape


def test_stats_accumulate_in_ndc_units() -> None:
    stats = _stats(6)
    g = stats.mean_grad()
    assert float(g[0]) == pytest.approx(1e-4 * 40) and float(g[1]) == pytest.approx(1e-4 * 30)
    assert float(g[5]) == 0.0 and int(stats.count[5]) == 0 and int(stats.count[0]) == 1
    assert float(stats.max_radii[0]) == 3.0 and float(stats.max_radii[5]) == 0.0
    with pytest.raises(ValueError, match="N=6"):
        stats.accumulate(torch.zeros(5, 2), torch.zeros(6), torch.ones(6, dtype=torch.bool),
                         80, 60)


def test_densify_clone_split_prune_counts_and_features_follow() -> None:
    model = _model_with_moments(_hand_made())
    g = model.detached()  # after the Adam step that created the moments
    before_moments = model.moments()["exp_avg"]
    stats, report = densify_and_prune(
        model, _stats(6), grad_threshold=2e-4, percent_dense=0.01, extent=1.0,
        prune_opacity=0.005, generator=torch.Generator().manual_seed(0))
    # 0 cloned, 1 split into 2 (original removed), 2 pruned (transparent)
    assert (report.before, report.cloned, report.split, report.pruned) == (6, 1, 1, 1)
    assert report.after == len(model) == 6 + 1 + 2 - 1 - 1 == 7
    assert len(stats) == 7 and float(stats.grad_accum.abs().sum()) == 0.0
    out = model.detached()
    # survivors in order: 0, 3, 4, 5, clone of 0, two children of 1
    ids = out.sh[:, 0, 0].round().long().tolist()
    assert ids == [0, 3, 4, 5, 0, 1, 1]
    torch.testing.assert_close(out.features, g.features[ids])  # features follow
    torch.testing.assert_close(out.sh[:, 1:], g.sh[ids][:, 1:])
    torch.testing.assert_close(out.means[4], g.means[0])  # clone is a copy
    torch.testing.assert_close(out.log_scales[5:], g.log_scales[[1, 1]] - math.log(1.6))
    assert not torch.equal(out.means[5], out.means[6])  # two different samples
    assert float((out.means[5:] - g.means[1]).norm(dim=1).max()) < 5 * 0.5 * math.sqrt(3)
    _check_optimizer_consistent(model)
    moments = model.moments()["exp_avg"]
    torch.testing.assert_close(moments.features[:4], before_moments.features[[0, 3, 4, 5]])
    assert float(moments.features[4:].abs().sum()) == 0.0  # new Gaussians start at zero
    assert float(moments.sh[4:].abs().sum()) == 0.0
    # the optimizer still steps on the new tensors
    loss = sum(p.sum() for p in model.params.values())
    loss.backward()
    model.optimizer.step()


def test_a_gaussian_budget_densifies_the_largest_gradients_first() -> None:
    """``max_gaussians`` lets a densification add only as many Gaussians as the budget has
    room for, the candidates of largest gradient first (Gaussian 0: 40e-4, a clone, before
    Gaussian 1: 30e-4, a split); pruning is unchanged."""
    for budget, expected in [(7, (1, 0, 1, 6)), (6, (0, 0, 1, 5)), (100, (1, 1, 1, 7))]:
        model = _model_with_moments(_hand_made())
        _, report = densify_and_prune(
            model, _stats(6), grad_threshold=2e-4, percent_dense=0.01, extent=1.0,
            prune_opacity=0.005, generator=torch.Generator().manual_seed(0),
            max_gaussians=budget)
        assert (report.cloned, report.split, report.pruned, report.after) == expected, budget
        assert len(model) == expected[3]
        _check_optimizer_consistent(model)
    with pytest.raises(ValueError, match="max_gaussians"):
        GaussianTrainConfig(max_gaussians=0)


def test_prune_too_big_in_world_and_on_screen() -> None:
    model = _model_with_moments(_hand_made())
    stats = DensifyStats.zeros(6)
    stats.max_radii[3] = 50.0
    _, report = densify_and_prune(
        model, stats, grad_threshold=1.0, percent_dense=0.01, extent=1.0, prune_opacity=0.005,
        generator=torch.Generator(), max_world_size=0.1, max_screen_size=20.0)
    # 1 and 4 are too big in the world, 3 too big on screen, 2 transparent
    assert (report.cloned, report.split, report.pruned, report.after) == (0, 0, 4, 2)
    assert model.detached().sh[:, 0, 0].round().long().tolist() == [0, 5]
    _check_optimizer_consistent(model)


def test_densify_before_any_optimizer_step() -> None:
    model = TrainableGaussians(_hand_made(), {name: 1e-3 for name in PARAM_NAMES})
    _, report = densify_and_prune(
        model, _stats(6), grad_threshold=2e-4, percent_dense=0.01, extent=1.0,
        prune_opacity=0.005, generator=torch.Generator().manual_seed(0))
    assert report.after == len(model) == 7 and not model.optimizer.state


def test_split_is_deterministic_given_the_generator() -> None:
    g = _hand_made()
    a = split_gaussians(g, torch.Generator().manual_seed(5))
    b = split_gaussians(g, torch.Generator().manual_seed(5))
    assert len(a) == 12 and torch.equal(a.means, b.means)
    assert not torch.equal(a.means, split_gaussians(g, torch.Generator().manual_seed(6)).means)


def test_reset_opacity_clamps_and_zeroes_moments() -> None:
    model = _model_with_moments(_hand_made())
    before = model.detached().opacities
    reset_opacity(model, 0.01)
    op = model.detached().opacities
    assert float(op.max()) <= 0.01 + 1e-7
    assert float(op[2]) == float(before[2]) < 0.01  # lower ones unchanged
    state = model.optimizer.state[model.params["opacity_logits"]]
    assert float(state["exp_avg"].abs().sum()) == 0.0
    assert float(state["exp_avg_sq"].abs().sum()) == 0.0
    _check_optimizer_consistent(model)


def test_trainable_gaussians_state_dict_round_trip() -> None:
    model = _model_with_moments(_hand_made())
    lrs = {name: 1e-3 for name in PARAM_NAMES}
    again = TrainableGaussians.from_state_dict(model.state_dict(), lrs)
    for name in PARAM_NAMES:
        assert torch.equal(model.params[name], again.params[name])
        a = model.optimizer.state[model.params[name]]
        b = again.optimizer.state[again.params[name]]
        assert torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])


# -- views, targets, extent -------------------------------------------------------------------


def test_views_are_resized_with_k(tiny_synthetic_dataset: Path) -> None:
    frames = load_synthetic(tiny_synthetic_dataset).split("train")[:2]
    views = load_views(frames, 40)
    assert views[0].image.shape == (30, 40, 3)
    assert (views[0].camera.width, views[0].camera.height) == (40, 30)
    assert views[0].camera.fx == pytest.approx(frames[0].camera.fx / 2)
    assert float(views[0].image.min()) >= 0.0 and float(views[0].image.max()) <= 1.0


def test_camera_extent_is_3dgs_nerfpp_norm() -> None:
    from stdloc.cameras import Camera

    cams = [Camera.from_params(10, 10, 5, 5, 10, 10, np.diag([1.0, 1.0, 1.0, 1.0]))]
    w2c = np.eye(4)
    w2c[:3, 3] = [-2.0, 0.0, 0.0]  # centre at x = 2
    cams.append(Camera.from_params(10, 10, 5, 5, 10, 10, w2c))
    center, radius = camera_extent(cams)
    np.testing.assert_allclose(center, [1.0, 0.0, 0.0])
    assert radius == pytest.approx(1.1)


def test_learning_rates_scale_means_by_extent() -> None:
    cfg = get_preset("paper")
    lrs = learning_rates(cfg, 2.0)
    assert set(lrs) == set(PARAM_NAMES)
    assert lrs["means"] == pytest.approx(cfg.position_lr(1) * 2.0)
    assert lrs["features"] == 1e-3


# -- the training stage -----------------------------------------------------------------------


def test_reference_map_is_complete_and_loadable(reference_map: Path) -> None:
    m = load_map_dir(reference_map, verify_checksum=True)
    meta, stage = m.meta, m.stage("gaussians")
    assert meta["feature_extractor"] == {"name": "alike-t", "dim": 64, "stride": 1}
    assert meta["camera_convention"] == "opencv_w2c"
    assert meta["working_resolution"] == {"longest_edge": None, "sizes": [[80, 60]]}
    assert stage["status"] == "complete" and stage["num_gaussians"] == len(m.gaussians)
    assert m.gaussians.feature_dim == 64 and m.gaussians.sh_degree == 1
    # the saved config has the background resolved (the synthetic room has none: black)
    assert GaussianTrainConfig.from_dict(stage["config"]) == tiny_config(
        background=(0.0, 0.0, 0.0))
    metrics = stage["metrics"]
    assert metrics["init"] == {"method": "dataset", "num_points": 3000}
    for key in ("query_psnr", "query_feature_cosine", "num_gaussians", "steps",
                "train_seconds"):
        assert key in metrics
    assert metrics["steps"] == 12 and metrics["num_query_views"] == 6
    # The run ends 4 steps after the opacity reset at step 8, so the map is still nearly
    # transparent: measured 7.05 dB (black images: 6.84 dB; the same run without the reset:
    # 10.19 dB). That colours are learned is test_training_learns_colours_and_features.
    assert 6.0 < metrics["query_psnr"] < 8.5  # measured 7.05 dB
    assert not (reference_map / CHECKPOINTS_DIR).exists()  # removed once complete


def test_training_learns_colours_and_features(tiny_synthetic_dataset: Path, map_dir: Path,
                                              alike_t: DenseExtractor) -> None:
    """30 steps without densification or opacity reset against the map after one step (the
    initial points): the query PSNR and feature cosine must rise well above it. Colours or
    features not learned, or renders from the wrong side of the camera, stay at or below it."""
    scene = load_synthetic(tiny_synthetic_dataset)

    def metrics_after(steps: int, out: Path) -> dict:
        config = tiny_config(steps=steps, densify_until=0, opacity_reset_interval=0)
        train_gaussians(scene, out, config, extractor=alike_t, progress=False)
        return load_map_dir(out).stage("gaussians")["metrics"]

    initial_dir = map_dir.parent / "initial"
    shutil.copytree(map_dir / CACHE_DIR, initial_dir / CACHE_DIR)
    initial, trained = metrics_after(1, initial_dir), metrics_after(30, map_dir)
    assert initial["query_psnr"] < 12.0  # measured 10.56 dB (black images: 6.84 dB)
    assert initial["query_feature_cosine"] < 0.2  # measured 0.033
    assert trained["query_psnr"] > 12.5  # measured 14.56 dB
    assert trained["query_psnr"] > initial["query_psnr"] + 3.0  # measured +4.00 dB
    assert trained["query_feature_cosine"] > 0.6  # measured 0.710
    assert trained["train_psnr"] > initial["train_psnr"] + 3.0  # measured 15.00 vs 10.99 dB


def test_coarse_steps_train_at_the_divided_resolution(tiny_synthetic_dataset: Path,
                                                     map_dir: Path,
                                                     alike_t: DenseExtractor) -> None:
    """The resolution schedule: 30 steps all at half the 80x60 images (coarse_until past the
    end) still learn colours and features, from the same initial points as
    test_training_learns_colours_and_features; the steps render 40x30 (the PSNR the loop logs
    compares like with like)."""
    scene = load_synthetic(tiny_synthetic_dataset)
    config = tiny_config(steps=30, densify_until=0, opacity_reset_interval=0, coarse_until=31)
    assert config.resolution_divisor(30) == 2 and config.resolution_divisor(31) == 1
    sizes = []
    train_gaussians(scene, map_dir, config, extractor=alike_t, progress=False,
                    callback=lambda step, model: sizes.append(step))
    metrics = load_map_dir(map_dir).stage("gaussians")["metrics"]
    assert sizes == list(range(1, 31))
    assert metrics["query_psnr"] > 12.5  # measured 14.53 dB (1 step: 10.56 dB)
    assert metrics["query_feature_cosine"] > 0.6  # measured 0.708


def test_coarse_view_rescales_the_camera_and_area_resizes_the_targets() -> None:
    K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
    camera = Camera(K, np.eye(4), 80, 60)
    image = torch.rand(60, 80, 3)
    target = torch.nn.functional.normalize(torch.randn(60, 80, 16), dim=-1).half()
    same = coarse_view(camera, image, target, 1, 1)
    assert same[0] is camera and same[1] is image and same[2] is target
    cam2, img2, tgt2 = coarse_view(camera, image, target, 1, 2)
    assert (cam2.width, cam2.height) == (40, 30)
    np.testing.assert_allclose(cam2.K[:2, :], K[:2, :] / 2)
    # each coarse pixel is the mean of its 2x2 block; features renormalised to unit length
    torch.testing.assert_close(img2[3, 5], image[6:8, 10:12].mean(dim=(0, 1)))
    block = target[6:8, 10:12].float().mean(dim=(0, 1))
    torch.testing.assert_close(tgt2[3, 5].float(), block / block.norm(), atol=2e-3, rtol=0)
    assert tgt2.dtype == torch.float16 and tgt2.shape == (30, 40, 16)
    # a stride-4 extractor's targets follow the coarse image: ceil(30 / 4) x ceil(40 / 4)
    _, _, tgt4 = coarse_view(camera, image, target[:15, :20], 4, 2)
    assert tgt4.shape == (8, 10, 16)
    with pytest.raises(ValueError, match="coarse_factor"):
        tiny_config(coarse_factor=0)


def test_feature_targets_are_cached_on_disk(reference_map: Path, tiny_synthetic_dataset: Path,
                                            alike_t: DenseExtractor) -> None:
    assert len(list((reference_map / CACHE_DIR / "features-alike-t").glob("*.npy"))) == 16 + 6
    assert len(list((reference_map / CACHE_DIR / "images").glob("*.npy"))) == 16 + 6
    views = load_views(load_synthetic(tiny_synthetic_dataset).split("train")[:3], None)

    class Exploding(torch.nn.Module):
        name, stride, descriptor_dim = "alike-t", 1, 64

        def forward(self, image: torch.Tensor) -> None:
            raise AssertionError("the cache should have been used")

    cached = compute_feature_targets(Exploding(), views, reference_map / CACHE_DIR)
    fresh = compute_feature_targets(alike_t, views, None)
    assert all(torch.equal(a, b) for a, b in zip(cached, fresh, strict=True))
    assert cached[0].shape == (60, 80, 64) and cached[0].dtype == torch.float16
    # the cached targets are read from disk when indexed, not held: the sequence keeps paths
    assert isinstance(cached, FeatureTargets) and isinstance(fresh, list)
    assert cached.shapes == [(60, 80, 64)] * 3 and target_sizes(cached) == [(60, 80)] * 3
    assert all(p.is_file() for p in cached.paths) and len(cached[1:]) == 2
    assert torch.equal(cached[1:][0], fresh[1])
    assert cached[0].data_ptr() != cached[0].data_ptr()  # a fresh read each time


def test_missing_cache_file_is_a_clear_error(tmp_path: Path, tiny_synthetic_dataset: Path,
                                            alike_t: DenseExtractor) -> None:
    views = load_views(load_synthetic(tiny_synthetic_dataset).split("train")[:2], 40)
    cached = compute_feature_targets(alike_t, views, tmp_path / "cache")
    cached.paths[1].unlink()
    assert cached[0].shape == (30, 40, 64)
    with pytest.raises(RuntimeError, match="cached feature map is missing or damaged"):
        cached[1]


def test_views_hold_uint8_pixels_on_the_host(tiny_synthetic_dataset: Path) -> None:
    from PIL import Image

    frame = load_synthetic(tiny_synthetic_dataset).split("train")[0]
    (view,) = load_views([frame], None)
    assert view.pixels.dtype == torch.uint8 and view.pixels.device.type == "cpu"
    expected = np.asarray(Image.open(frame.image_path).convert("RGB"), np.float32) / 255.0
    assert torch.equal(view.image, torch.from_numpy(expected))  # exactly the old float image
    assert torch.equal(view.image_on("cpu"), view.image)
    assert view.in_memory


def test_views_with_a_cache_read_their_pixels_from_disk(tmp_path: Path,
                                                        tiny_synthetic_dataset: Path) -> None:
    frames = load_synthetic(tiny_synthetic_dataset).split("train")[:2]
    held = load_views(frames, 40)
    cached = load_views(frames, 40, tmp_path)
    files = sorted((tmp_path / "images").glob("*.npy"))
    assert len(files) == 2 and not cached[0].in_memory and cached[0].source in files
    for a, b in zip(held, cached, strict=True):
        assert torch.equal(a.pixels, b.pixels) and b.pixels.dtype == torch.uint8
        assert (a.camera.width, a.camera.fx) == (b.camera.width, b.camera.fx)
    assert cached[0].pixels.data_ptr() != cached[0].pixels.data_ptr()  # a fresh read each time
    # a second load reuses the files (same paths, not rewritten)
    first = cached[0].source
    stamp = first.stat().st_mtime_ns
    again = load_views(frames, 40, tmp_path)
    assert again[0].source == first and first.stat().st_mtime_ns == stamp
    # another working size is another file; a damaged file is rewritten on load, a missing
    # one at use is a clear error
    assert load_views(frames[:1], 20, tmp_path)[0].source not in files
    first.write_bytes(b"not a npy file")
    assert torch.equal(load_views(frames, 40, tmp_path)[0].pixels, held[0].pixels)
    cached[1].source.unlink()
    with pytest.raises(RuntimeError, match=r"cached image of view .* is missing or damaged"):
        _ = cached[1].pixels


def test_memory_estimate_refuses_what_cannot_fit(tiny_synthetic_dataset: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from stdloc.mapping import views as views_mod

    views = load_views(load_synthetic(tiny_synthetic_dataset).split("train"), None)
    est = mapping_memory(views, 64, 3000)
    assert est["images"] == 16 * 80 * 60 * 3 and est["detector_targets"] == 16 * 80 * 60 // 5
    # views read from a cache hold no images
    assert mapping_memory(load_views(load_synthetic(tiny_synthetic_dataset).split("train"),
                                     None, tmp_path), 64, 3000)["images"] == 0
    assert est["gaussians"] == 3000 * 5 * (59 + 64) * 16
    monkeypatch.setattr(views_mod, "_available_host_bytes", lambda: 10**12)
    check_memory(est, torch.device("cpu"))
    monkeypatch.setattr(views_mod, "_available_host_bytes", lambda: 1000)
    with pytest.raises(MemoryError, match=r"host memory.*--longest-edge"):
        check_memory(est, torch.device("cpu"))


def test_same_seed_gives_byte_identical_ply(reference_map: Path, tiny_synthetic_dataset: Path,
                                           alike_t: DenseExtractor, map_dir: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    # again through the data-dir entry point, the extractor found via STDLOC_WEIGHTS_DIR
    monkeypatch.setenv("STDLOC_WEIGHTS_DIR", str(_weights_dir()))
    again = train_gaussians_from_dir(tiny_synthetic_dataset, map_dir, tiny_config(),
                                     progress=False)
    assert _ply_bytes(again) == _ply_bytes(reference_map)
    assert not (again / CACHE_DIR).exists()  # the feature cache goes with the checkpoints
    scene = load_synthetic(tiny_synthetic_dataset)
    other_dir = map_dir.parent / "other"
    shutil.copytree(reference_map / CACHE_DIR, other_dir / CACHE_DIR)
    other = train_gaussians(scene, other_dir, tiny_config(seed=1, steps=6), extractor=alike_t,
                            progress=False)
    assert _ply_bytes(other) != _ply_bytes(reference_map)


class _InterruptError(Exception):
    pass


def test_resume_after_interruption_matches_uninterrupted(
        reference_map: Path, tiny_synthetic_dataset: Path, alike_t: DenseExtractor,
        map_dir: Path) -> None:
    scene = load_synthetic(tiny_synthetic_dataset)
    out = map_dir

    def interrupt(step: int, model: TrainableGaussians) -> None:
        if step == 7:
            raise _InterruptError

    with pytest.raises(_InterruptError):
        train_gaussians(scene, out, tiny_config(), extractor=alike_t, progress=False,
                        callback=interrupt)
    # never a half-written map: no map.json, no PLY; the step-5 checkpoint is there
    assert not (out / MAP_JSON).exists() and not (out / GAUSSIANS_PLY).exists()
    assert [p.name for p in (out / CHECKPOINTS_DIR).iterdir()] == ["step_0000005.pt"]
    with pytest.raises(MapFormatError, match="not a complete stdloc map"):
        load_map_dir(out)
    # another result-affecting config cannot resume from it
    with pytest.raises(ValueError, match=r"lambda_dssim: 0\.2 vs 0\.3"):
        train_gaussians(scene, out, tiny_config(lambda_dssim=0.3), extractor=alike_t,
                        progress=False)
    # runtime-only fields may differ; the result equals the uninterrupted run's
    steps_seen: list[int] = []
    train_gaussians(scene, out, tiny_config(checkpoint_every=0, log_every=1),
                    extractor=alike_t, progress=False,
                    callback=lambda step, model: steps_seen.append(step))
    assert steps_seen == list(range(6, 13))
    assert _ply_bytes(out) == _ply_bytes(reference_map)


def test_low_dimensional_features_train_through_a_decoder_and_resume(
        tiny_synthetic_dataset: Path, alike_t: DenseExtractor, map_dir: Path) -> None:
    """feature_dim=16 (Feature 3DGS's speed-up module): the Gaussians blend 16 channels, a
    learned 64 x 16 decoder maps them to ALIKE-t's 64, the map stores the decoded features
    (rank 16), the config records 16, and a run interrupted after its step-5 checkpoint
    (which holds the decoder and its Adam state) ends byte-identical to an uninterrupted
    one."""
    scene = load_synthetic(tiny_synthetic_dataset)
    config = tiny_config(steps=30, densify_until=0, opacity_reset_interval=0, feature_dim=16)
    whole = map_dir.parent / "whole16"
    shutil.copytree(map_dir / CACHE_DIR, whole / CACHE_DIR)
    train_gaussians(scene, whole, config, extractor=alike_t, progress=False)
    loaded = load_map_dir(whole)
    assert loaded.feature_dim == 64 and loaded.stage("gaussians")["config"]["feature_dim"] == 16
    features = load_ply(whole / GAUSSIANS_PLY).features.double()
    assert int(torch.linalg.matrix_rank(features, rtol=1e-6)) == 16
    metrics = loaded.stage("gaussians")["metrics"]
    # measured 0.701 (64-D: 0.710, test_training_learns_colours_and_features)
    assert metrics["query_feature_cosine"] > 0.6

    def interrupt(step: int, model: TrainableGaussians) -> None:
        if step == 7:
            raise _InterruptError

    with pytest.raises(_InterruptError):
        train_gaussians(scene, map_dir, config, extractor=alike_t, progress=False,
                        callback=interrupt)
    train_gaussians(scene, map_dir, config, extractor=alike_t, progress=False)
    assert _ply_bytes(map_dir) == _ply_bytes(whole)
    with pytest.raises(ValueError, match="feature_dim=65 exceeds the extractor's 64"):
        train_gaussians(scene, map_dir.parent / "too_wide", tiny_config(feature_dim=65),
                        extractor=alike_t, progress=False)
    _check_low_dim_rendering(whole, alike_t)


def _check_low_dim_rendering(map_dir: Path, extractor: DenseExtractor) -> None:
    """A low-dimensional map records its decoder; localization renders the 16 channels and
    decodes them as training did, or (``low_dim_features=False``) the stored 64."""
    from stdloc.gaussians import encode_features
    from stdloc.landmarks import Landmarks
    from stdloc.localize import Localizer, LocalizerConfig
    from stdloc.render import render

    loaded = load_map_dir(map_dir)
    weight = torch.tensor(loaded.stage("gaussians")["feature_decoder"])
    assert weight.shape == (64, 16)
    low, w = encode_features(loaded.gaussians, weight)
    assert low.feature_dim == 16
    torch.testing.assert_close(low.features @ w.t(), loaded.gaussians.features, atol=1e-5,
                               rtol=1e-4)
    K = np.array([[80.0, 0.0, 40.0], [0.0, 80.0, 30.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, _look_at_centre(loaded.gaussians), 80, 60)
    out = render(low, cam, render_rgb=False, feature_decoder=w)
    assert out.features.shape == (60, 80, 64)
    ref = torch.nn.functional.normalize(render(low, cam, render_rgb=False).features @ w.t(),
                                        dim=-1)
    torch.testing.assert_close(out.features, ref)
    covered = out.alpha > 0.5
    assert covered.any()
    torch.testing.assert_close(out.features.norm(dim=-1)[covered],
                               torch.ones(int(covered.sum())))
    with pytest.raises(ValueError, match=r"feature_decoder must be \[D, 16\]"):
        render(low, cam, feature_decoder=w.t())
    n = 4
    landmarks = Landmarks(np.arange(n), np.zeros((n, 3), np.float32),
                          np.eye(n, 64, dtype=np.float32), np.ones(n, np.float32))
    for flag, dim in ((True, 16), (False, 64)):
        loc = Localizer(loaded.gaussians, landmarks, None, extractor, 80,
                        LocalizerConfig(low_dim_features=flag), feature_decoder=weight)
        assert loc.gaussians.feature_dim == dim and loc.feature_dim == 64
        assert (loc.feature_decoder is not None) == flag


def _look_at_centre(gaussians: FeatureGaussians) -> np.ndarray:
    """A world-to-camera pose 1 m from the Gaussians' centre, looking at it."""
    from stdloc.geometry import look_at

    centre = gaussians.means.detach().double().mean(0).numpy()
    return look_at(centre + np.array([0.0, -1.0, 0.2]), centre)


def test_decoding_a_render_equals_rendering_decoded_features() -> None:
    """The decoder is linear without a bias and alpha blending is linear, so the map may store
    decoded per-Gaussian features: the rendered low-dimensional map, decoded, equals the
    render of the decoded Gaussians."""
    from stdloc.mapping.decoder import FeatureDecoder
    from stdloc.render import render

    gen = torch.Generator().manual_seed(0)
    xyz = torch.rand(400, 3, generator=gen).double().numpy() * 2 - 1 + np.array([0, 0, 4])
    low = FeatureGaussians.from_point_cloud(PointCloud(xyz, np.full((400, 3), 0.5)), 8,
                                            sh_degree=0, init_opacity=0.5, seed=1)
    decoder = FeatureDecoder.initial(64, 8, 1e-2, gen)
    K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])
    camera = Camera(K, np.eye(4), 64, 48)
    decoded_render = decoder.decode(render(low, camera).features).detach()
    render_decoded = render(decoder.decode_gaussians(low), camera).features
    assert render_decoded.shape == (48, 64, 64)
    torch.testing.assert_close(decoded_render, render_decoded, atol=1e-5, rtol=1e-4)
    w = decoder.weight.detach()
    torch.testing.assert_close(w.t() @ w, torch.eye(8), atol=1e-5, rtol=0)  # orthonormal


def test_complete_map_is_not_retrained(reference_map: Path, tiny_synthetic_dataset: Path,
                                       alike_t: DenseExtractor) -> None:
    scene = load_synthetic(tiny_synthetic_dataset)

    def never(step: int, model: TrainableGaussians) -> None:
        raise AssertionError("a complete map must not be retrained")

    before = (reference_map / MAP_JSON).read_bytes()
    train_gaussians(scene, reference_map, tiny_config(log_every=1), extractor=alike_t,
                    progress=False, callback=never)
    assert (reference_map / MAP_JSON).read_bytes() == before
    with pytest.raises(ValueError, match="already holds Feature Gaussians trained with another"):
        train_gaussians(scene, reference_map, tiny_config(steps=13), extractor=alike_t,
                        progress=False)


def test_failure_while_writing_the_map_leaves_no_map_json(
        tiny_synthetic_dataset: Path, alike_t: DenseExtractor, map_dir: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    out = map_dir
    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(result_mod, "save_map_json", broken)
    scene = load_synthetic(tiny_synthetic_dataset)
    with pytest.raises(OSError, match="disk full"):
        train_gaussians(scene, out, tiny_config(steps=2), extractor=alike_t, progress=False)
    assert not (out / MAP_JSON).exists()
    assert not list(out.glob(".*.tmp"))
    with pytest.raises(MapFormatError, match="map.json: not found"):
        load_map_dir(out)


def test_densify_and_reset_run_at_their_steps_in_the_loop(
        tiny_synthetic_dataset: Path, alike_t: DenseExtractor, map_dir: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    real_densify, real_reset = densify_mod.densify_and_prune, densify_mod.reset_opacity

    def spy_densify(*args, **kwargs):
        calls.append("densify")
        return real_densify(*args, **kwargs)

    def spy_reset(*args, **kwargs):
        calls.append("reset")
        return real_reset(*args, **kwargs)

    monkeypatch.setattr(densify_mod, "densify_and_prune", spy_densify)
    monkeypatch.setattr(densify_mod, "reset_opacity", spy_reset)
    events: dict[int, list[str]] = {}
    max_opacity: dict[int, float] = {}

    def record(step: int, model: TrainableGaussians) -> None:
        events[step] = list(calls)
        calls.clear()
        max_opacity[step] = float(model.detached().opacities.max())

    cfg = tiny_config(steps=12, checkpoint_every=0)
    train_gaussians(load_synthetic(tiny_synthetic_dataset), map_dir, cfg, extractor=alike_t,
                    progress=False, callback=record)
    # densify at 4 and 8 (from 4, every 4, until 11 exclusive), reset at 8 (after densify)
    assert {s: e for s, e in events.items() if e} == {4: ["densify"], 8: ["densify", "reset"]}
    assert max_opacity[8] <= 0.01 + 1e-6 < max_opacity[7]


def test_training_without_points_is_a_clear_error(tiny_synthetic_dataset: Path,
                                                  alike_t: DenseExtractor,
                                                  tmp_path: Path) -> None:
    scene = load_synthetic(tiny_synthetic_dataset)
    no_points = dataclasses.replace(scene, points=PointCloud(np.zeros((0, 3)), np.zeros((0, 3))))
    with pytest.raises(ValueError, match="the dataset has no point cloud .init='dataset'"):
        train_gaussians(no_points, tmp_path, tiny_config(init="dataset"), extractor=alike_t,
                        progress=False)
    with pytest.raises(ValueError, match="config names 'alike-n'"):
        train_gaussians(scene, tmp_path, tiny_config(extractor="alike-n"), extractor=alike_t,
                        progress=False)


def test_masked_pixels_add_no_loss_and_no_gradient() -> None:
    from stdloc.mapping.train import masked_prediction

    gen = torch.Generator().manual_seed(0)
    pred = torch.rand(6, 8, 3, generator=gen, requires_grad=True)
    target = torch.rand(6, 8, 3, generator=gen)
    mask = torch.ones(6, 8, dtype=torch.bool)
    mask[:, :4] = False
    out = masked_prediction(pred, target, mask)
    assert torch.equal(out[:, :4], target[:, :4]) and torch.equal(out[:, 4:], pred[:, 4:])
    out.sub(target).abs().sum().backward()
    assert pred.grad[:, :4].abs().max() == 0 and pred.grad[:, 4:].abs().min() > 0
    # a mask at the image resolution applies to a half-resolution feature map (nearest)
    feats = torch.rand(3, 4, 5, generator=gen)
    small = masked_prediction(feats, torch.zeros(3, 4, 5), mask)
    assert torch.equal(small[:, :2], torch.zeros(3, 2, 5)) and torch.equal(small[:, 2:],
                                                                           feats[:, 2:])
    assert masked_prediction(pred, target, None) is pred


def test_load_views_reads_the_frame_masks(tiny_synthetic_dataset: Path, tmp_path: Path) -> None:
    from PIL import Image

    from stdloc.data.preprocess import attach_masks

    frames = load_synthetic(tiny_synthetic_dataset).split("train")[:2]
    masks = tmp_path / "masks"
    for f in frames:
        m = np.full((f.camera.height, f.camera.width), 255, np.uint8)
        m[:, : f.camera.width // 2] = 0
        (masks / f.name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(m).save(masks / (Path(f.name).with_suffix(".png")))
    views = load_views(attach_masks(frames, masks), longest_edge=40)
    for v in views:
        assert v.mask is not None and v.mask.shape == (v.camera.height, v.camera.width)
        assert not v.mask[:, :20].any() and v.mask[:, 20:].all()
    assert load_views(frames, None)[0].mask is None


def test_cpu_real_preset_widens_only_the_densification() -> None:
    from stdloc.mapping.pipeline import get_map_preset

    quick, real = get_preset("cpu-quick").to_dict(), get_preset("cpu-real").to_dict()
    assert {k for k in quick if quick[k] != real[k]} == {"steps", "densify_until"}
    assert real["steps"] == 1500 and real["densify_until"] == 900
    maps = get_map_preset("cpu-real")
    assert maps.detector == get_map_preset("cpu-quick").detector
    assert get_map_preset("cpu-real", longest_edge=320).gaussians.longest_edge == 320


def test_cpu_fast_preset_is_cpu_quick_in_a_quarter_of_the_steps() -> None:
    """cpu-fast: cpu-quick's schedule scaled to 250 steps (the variant measured on the
    cross-validated real scenes, docs/tuning.md), everything else cpu-quick's."""
    from stdloc.mapping.pipeline import get_map_preset

    quick, fast = get_preset("cpu-quick").to_dict(), get_preset("cpu-fast").to_dict()
    schedule = {"steps", "coarse_until", "densify_from", "densify_until", "densify_interval"}
    assert {k for k in quick if quick[k] != fast[k]} == schedule
    assert {k: fast[k] for k in sorted(schedule)} == {
        "coarse_until": 162, "densify_from": 25, "densify_interval": 25, "densify_until": 88,
        "steps": 250}
    assert fast["densify_until"] < fast["coarse_until"] < fast["steps"]
    assert get_map_preset("cpu-fast").detector == get_map_preset("cpu-quick").detector
