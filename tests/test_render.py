"""Rasterizer tests: known answers, backend parity (forward + gradients), gradcheck, errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from stdloc.cameras import Camera
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import look_at
from stdloc.render import render, resolve_backend
from stdloc.render.cpu_backend import rasterize_cpu
from stdloc.render.sh import SH_C0
from stdloc.render.torch_backend import T_MIN, rasterize_torch


def random_gaussians(n: int, d: int, dtype=torch.float64, seed: int = 0, sh_k: int = 16,
                     spread: float = 1.0, log_scale: float = -2.5) -> FeatureGaussians:
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype)

    return FeatureGaussians(r(n, 3) * spread, r(n, 4), r(n, 3) * 0.3 + log_scale, r(n),
                            r(n, sh_k, 3) * 0.3, r(n, d))


def camera(width: int = 64, height: int = 48, eye=(0.0, -4.0, 0.5)) -> Camera:
    f = 0.9 * width
    return Camera.from_params(f, f, width / 2, height / 2, width, height,
                              look_at(np.array(eye), np.zeros(3)))


def loss_of(out) -> torch.Tensor:
    """A loss touching every output with non-uniform weights."""
    g = torch.Generator().manual_seed(1)
    terms = [out.rgb, out.features, out.depth, out.alpha]
    return sum((t * torch.rand(t.shape, generator=g, dtype=t.dtype)).sum() for t in terms)


# -- known answers ------------------------------------------------------------------------------


def single_gaussian(z: float = 2.0, sigma: float = 0.05, opacity: float = 0.6,
                    rgb=(0.2, 0.5, 0.9)) -> FeatureGaussians:
    dtype = torch.float64
    logit = math.log(opacity / (1 - opacity))
    sh = ((torch.tensor(rgb, dtype=dtype) - 0.5) / SH_C0).reshape(1, 1, 3)
    return FeatureGaussians(
        torch.tensor([[0.0, 0.0, z]], dtype=dtype), torch.tensor([[1.0, 0, 0, 0]], dtype=dtype),
        torch.full((1, 3), math.log(sigma), dtype=dtype), torch.tensor([logit], dtype=dtype),
        sh, torch.tensor([[3.0, 4.0]], dtype=dtype))


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_single_gaussian_matches_closed_form(backend):
    W, H, f, z, sigma, o = 33, 25, 40.0, 2.0, 0.05, 0.6
    cam = Camera.from_params(f, f, W / 2, H / 2, W, H)  # identity pose, looking down +z
    bg = (0.1, 0.1, 0.1)
    out = render(single_gaussian(z, sigma, o), cam, backend=backend, background=bg)
    var2d = (f * sigma / z) ** 2 + 0.3  # EWA projection + low-pass
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    d2 = (xs - W / 2) ** 2 + (ys - H / 2) ** 2
    alpha = o * np.exp(-0.5 * d2 / var2d)
    alpha[alpha < 1 / 255] = 0
    np.testing.assert_allclose(out.alpha.numpy(), alpha, atol=1e-12)
    rgb = np.array([0.2, 0.5, 0.9])
    expected = alpha[..., None] * rgb + (1 - alpha[..., None]) * np.array(bg)
    np.testing.assert_allclose(out.rgb.numpy(), expected, atol=1e-12)
    mask = alpha > 0
    np.testing.assert_allclose(out.depth.numpy()[mask], z, rtol=1e-12)
    assert (out.depth.numpy()[~mask] == 0).all()
    np.testing.assert_allclose(out.features.numpy()[mask], np.tile([0.6, 0.8], (mask.sum(), 1)))


def test_transmittance_stops_at_threshold():
    """A stack of opaque Gaussians: compositing stops before T drops below 1e-4."""
    n = 10
    dtype = torch.float64
    gs = FeatureGaussians(
        torch.tensor([[0.0, 0.0, 2.0 + 0.1 * i] for i in range(n)], dtype=dtype),
        torch.tensor([[1.0, 0, 0, 0]] * n, dtype=dtype), torch.full((n, 3), -1.0, dtype=dtype),
        torch.full((n,), 2.0, dtype=dtype), torch.zeros(n, 1, 3, dtype=dtype),
        torch.ones(n, 1, dtype=dtype))
    cam = Camera.from_params(20, 20, 8.5, 8.5, 16, 16)  # Gaussians project onto pixel (8, 8)
    for backend in ("torch", "cpu"):
        out = render(gs, cam, backend=backend)
        a = 1 / (1 + math.exp(-2.0))  # alpha of each (centre pixel, well below the 0.99 cap)
        k = math.floor(math.log(T_MIN) / math.log(1 - a))  # Gaussians composited before stop
        assert out.alpha[8, 8].item() == pytest.approx(1 - (1 - a) ** k, rel=1e-12)


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_nothing_visible_gives_background(backend):
    gs = random_gaussians(20, 4)
    gs.means.data[:, 2] -= 100.0  # all behind a camera at the origin looking down +z
    cam = Camera.from_params(30, 30, 16, 12, 32, 24)
    out = render(gs, cam, backend=backend, background=(0.3, 0.2, 0.1))
    assert out.alpha.abs().max() == 0 and out.depth.abs().max() == 0
    assert torch.allclose(out.rgb, torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64))
    assert not out.visible.any() and (out.radii == 0).all()


# -- parity between backends --------------------------------------------------------------------


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-9), (torch.float32, 2e-4)])
def test_native_matches_torch_forward_and_gradients(dtype, rtol):
    cam = camera(80, 60)
    results = {}
    for backend in ("torch", "cpu"):
        gs = random_gaussians(800, 8, dtype=dtype).requires_grad_(True)
        out = render(gs, cam, backend=backend, background=(0.2, 0.3, 0.4))
        loss_of(out).backward()
        results[backend] = (out, gs)
    (o_t, g_t), (o_c, g_c) = results["torch"], results["cpu"]
    assert o_c.backend == "cpu" and o_t.backend == "torch"
    assert int(o_t.visible.sum()) > 500
    for name in ("rgb", "features", "depth", "alpha"):
        a, b = getattr(o_t, name).detach(), getattr(o_c, name).detach()
        assert (a - b).abs().max() <= rtol * max(1.0, a.abs().max()), name
    for name, t in g_t.tensors().items():
        a, b = t.grad, g_c.tensors()[name].grad
        scale = a.abs().max()
        assert scale > 0, f"no gradient reached {name}"
        assert (a - b).abs().max() <= rtol * 10 * scale, name
    # screen-space mean gradients (densification statistics) agree too
    assert torch.allclose(o_t.means2d.grad, o_c.means2d.grad, rtol=rtol * 10,
                          atol=rtol * 10 * o_t.means2d.grad.abs().max().item())


def test_parity_with_non_tile_multiple_sizes_and_many_channels():
    cam = camera(37, 29)
    outs = [render(random_gaussians(300, 61, seed=3), cam, backend=b) for b in ("torch", "cpu")]
    assert outs[0].features.shape == (29, 37, 61)
    for name in ("rgb", "features", "depth", "alpha"):
        assert torch.allclose(getattr(outs[0], name), getattr(outs[1], name), atol=1e-10)


# -- gradcheck ----------------------------------------------------------------------------------


def _tiny_screen_space(dtype=torch.float64):
    """Screen-space Gaussians whose alpha stays in [1/255, 0.99] over a 7x5 image (smooth)."""
    g = torch.Generator().manual_seed(0)
    n, C = 5, 4
    means2d = torch.rand(n, 2, generator=g, dtype=dtype) * torch.tensor([7.0, 5.0], dtype=dtype)
    sig = 4.0 + torch.rand(n, generator=g, dtype=dtype)
    conics = torch.stack([1 / sig**2, 0.02 * torch.randn(n, generator=g, dtype=dtype),
                          1 / (sig * 1.2) ** 2], -1)
    colors = torch.rand(n, C, generator=g, dtype=dtype)
    opac = 0.3 + 0.4 * torch.rand(n, generator=g, dtype=dtype)
    order = torch.arange(n)
    ranges = torch.tensor([0, n])
    return means2d, conics, colors, opac, ranges, order, torch.rand(C, dtype=dtype)


@pytest.mark.parametrize("fn", [rasterize_cpu, rasterize_torch], ids=["cpu", "torch"])
def test_rasterizer_gradcheck(fn):
    means2d, conics, colors, opac, ranges, order, bg = _tiny_screen_space()
    inputs = tuple(t.requires_grad_(True) for t in (means2d, conics, colors, opac))

    def f(m, c, col, o):
        img, alpha = fn(m, c, col, o, ranges, order, 7, 5, 16, bg)
        return img, alpha

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_full_render_gradcheck(backend):
    """Through projection, SH, two-step normalisation and compositing, w.r.t. every parameter."""
    cam = Camera.from_params(12, 12, 6, 5, 12, 10, look_at([0, -3, 0.2], [0, 0, 0]))
    base = random_gaussians(4, 3, seed=5, sh_k=4, spread=0.15, log_scale=0.0)
    base.opacity_logits.data[:] = torch.tensor([-0.5, 0.0, 0.3, -0.2], dtype=torch.float64)
    names = base.field_names()

    def f(*tensors):
        gs = FeatureGaussians(**dict(zip(names, tensors, strict=True)))
        out = render(gs, cam, backend=backend)
        return out.rgb, out.features, out.depth, out.alpha

    inputs = tuple(t.clone().requires_grad_(True) for t in base.tensors().values())
    out = render(base, cam, backend=backend)
    assert out.alpha.min() > 1 / 255, "test scene must cover the image smoothly"
    # fast mode (random projections of the Jacobian) keeps the slow torch reference quick
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4,
                                    fast_mode=backend == "torch")


# -- selection and errors -----------------------------------------------------------------------


def test_auto_backend_on_cpu_is_native():
    assert resolve_backend("auto", torch.device("cpu")) == "cpu"


_NO_COMPILER_SCRIPT = """
import logging, sys, warnings
logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(levelname)s %(message)s")
import torch
from stdloc.render import render, resolve_backend
sys.path.insert(0, sys.argv[1])
from test_render import camera, random_gaussians
gs, cam = random_gaussians(20, 4, dtype=torch.float32), camera()
outs = [render(gs, cam) for _ in range(3)]
ref = render(gs, cam, backend="torch")
print("backend", resolve_backend("auto", torch.device("cpu")), outs[-1].backend)
print("equal", all(torch.equal(o.features, ref.features) for o in outs))
"""


def test_no_compiler_falls_back_to_torch_with_one_warning(tmp_path) -> None:
    """Without a C++ compiler (none on the PATH, an empty extension cache) rendering on the
    CPU uses the torch rasterizer, and says so once, not on every render."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "CXX"}
    env.update(PATH=str(tmp_path / "empty-bin"), TORCH_EXTENSIONS_DIR=str(tmp_path / "ext"))
    out = subprocess.run([sys.executable, "-c", _NO_COMPILER_SCRIPT,
                          str(Path(__file__).parent)], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "backend torch torch" in out.stdout and "equal True" in out.stdout
    warnings = [ln for ln in out.stdout.splitlines() if ln.startswith("WARNING")]
    assert len(warnings) == 1 and "needs a C++ compiler" in warnings[0], out.stdout


def test_backend_errors():
    gs, cam = random_gaussians(5, 2), camera()
    with pytest.raises(ValueError, match="unknown render backend 'vulkan'"):
        render(gs, cam, backend="vulkan")
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        render(gs, cam, backend="gsplat")


def test_render_without_features():
    out = render(random_gaussians(50, 16), camera(), render_features=False)
    assert out.features is None and out.rgb.shape == (48, 64, 3)


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_features_and_depth_only_equal_the_full_render(backend):
    """What localization renders (no SH, no colour) is the full render's features, depth and
    alpha, to the bit, on a non-black background."""
    gs, cam = random_gaussians(300, 16, sh_k=16), camera()
    full = render(gs, cam, backend=backend, background=(0.2, 0.5, 0.9))
    lean = render(gs, cam, backend=backend, render_rgb=False, background=(0.2, 0.5, 0.9))
    assert lean.rgb is None and full.rgb is not None
    assert lean.features.shape == full.features.shape == (48, 64, 16)
    for name in ("features", "depth", "alpha", "radii", "visible"):
        a, b = getattr(full, name), getattr(lean, name)
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12) if a.is_floating_point() \
            else torch.equal(a, b), name


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gsplat_matches_torch_on_cuda():
    pytest.importorskip("gsplat", reason="gsplat not installed (pip install 'stdloc[cuda]')")
    cam = camera(96, 72)
    gs = random_gaussians(2000, 16, dtype=torch.float32).to("cuda")
    ref = render(gs, cam, backend="torch")
    got = render(gs, cam, backend="gsplat")
    lean = render(gs, cam, backend="gsplat", render_rgb=False)
    assert lean.rgb is None and torch.allclose(lean.features, got.features, atol=1e-5)
    assert torch.allclose(lean.depth, got.depth, atol=1e-5)
    for name in ("rgb", "features", "alpha"):
        diff = (getattr(ref, name) - getattr(got, name)).abs()
        # gsplat caps alpha at 0.999 (3DGS 0.99) and bins with its own radius: compare robustly
        assert diff.mean() < 2e-3 and torch.quantile(diff.flatten()[:1_000_000], 0.99) < 2e-2, name
    valid = (ref.alpha > 0.5) & (got.alpha > 0.5)
    assert (ref.depth[valid] - got.depth[valid]).abs().median() < 1e-2


def test_native_projection_matches_torch_including_fov_clamp():
    """Native EWA projection vs the autograd reference, with many means outside the 1.3x FOV
    (where the Jacobian is clamped) and some behind the camera."""
    from stdloc.render.cpu_backend import project_cpu
    from stdloc.render.projection import project_gaussians

    cam = camera(40, 30)
    K = torch.as_tensor(cam.K)
    w2c = torch.as_tensor(cam.w2c)
    gs = random_gaussians(400, 1, spread=4.0, log_scale=-1.5)
    results = []
    for fn in (project_gaussians, project_cpu):
        params = [t.clone().requires_grad_(True) for t in (gs.means, gs.quats, gs.log_scales)]
        p = fn(params[0], params[1], params[2].exp(), K, w2c, 40, 30)
        g = torch.Generator().manual_seed(2)
        vis = p.visible
        loss = sum((t[vis] * torch.randn(t[vis].shape, generator=g, dtype=t.dtype)).sum()
                   for t in (p.means2d, p.conics, p.depths))
        loss.backward()
        results.append((p, [t.grad for t in params]))
    (pt, gt), (pc, gc) = results
    assert pt.visible.sum() > 50 and (~pt.visible).sum() > 50
    assert torch.equal(pt.radii, pc.radii) and torch.equal(pt.rects, pc.rects)
    vis = pt.visible
    for a, b in ((pt.means2d, pc.means2d), (pt.conics, pc.conics), (pt.depths, pc.depths)):
        assert torch.allclose(a[vis], b[vis], rtol=1e-10, atol=1e-12)
    for a, b in zip(gt, gc, strict=True):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-10 * a.abs().max())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_tile_binning_equals_torch(dtype):
    """Same per-tile lists, same front-to-back order (ties in depth by index), culled and
    off-screen Gaussians left out."""
    from stdloc.render.cpu_backend import bin_tiles_cpu
    from stdloc.render.projection import bin_tiles, project_gaussians

    cam = camera(70, 50)
    gs = random_gaussians(600, 1, dtype=dtype, spread=3.0, log_scale=-1.8)
    with torch.no_grad():
        p = project_gaussians(gs.means, gs.quats, gs.log_scales.exp(),
                              torch.as_tensor(cam.K, dtype=dtype),
                              torch.as_tensor(cam.w2c, dtype=dtype), 70, 50)
    p.depths[::7] = p.depths[3]  # ties: broken by index in both
    assert p.visible.sum() > 100 and (~p.visible).sum() > 50
    ranges, lists = bin_tiles(p)
    ranges_c, lists_c = bin_tiles_cpu(p)
    assert ranges_c.dtype == lists_c.dtype == torch.long
    assert torch.equal(ranges, ranges_c) and torch.equal(lists, lists_c)
    assert len(lists) > 2 * int(p.visible.sum())  # many Gaussians cover several tiles
    nothing = dataclasses.replace(p, radii=torch.zeros_like(p.radii))
    ranges_0, lists_0 = bin_tiles_cpu(nothing)
    assert torch.equal(ranges_0, torch.zeros(5 * 4 + 1, dtype=torch.long)) and len(lists_0) == 0


def test_fused_normalize_matches_functional_normalize():
    from stdloc.render.fused import normalize_last_dim

    x = torch.randn(5, 7, 6, dtype=torch.float64)
    x[0, 0] = 0.0  # a pixel nothing was composited into
    assert torch.allclose(normalize_last_dim(x), torch.nn.functional.normalize(x, dim=-1))
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(normalize_last_dim, (x[1:],), eps=1e-6, atol=1e-8)
    g = torch.randn_like(x)
    (a,) = torch.autograd.grad(normalize_last_dim(x), x, g)
    (b,) = torch.autograd.grad(torch.nn.functional.normalize(x, dim=-1), x, g)
    assert torch.allclose(a, b)


def test_native_backward_is_deterministic():
    """Same inputs, same thread count -> bitwise identical gradients (maps must reproduce)."""
    cam = camera(96, 64)
    grads = []
    for _ in range(3):
        gs = random_gaussians(1500, 8, dtype=torch.float32).requires_grad_(True)
        loss_of(render(gs, cam, backend="cpu")).backward()
        grads.append([t.grad.clone() for t in gs.tensors().values()])
    for other in grads[1:]:
        assert all(torch.equal(a, b) for a, b in zip(grads[0], other, strict=True))


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_unit_feature_gaussians_render_the_same(backend):
    """The localizer's map (features normalised once) renders the normalised features of the
    original map; whole-set operations give back plain FeatureGaussians."""
    gs, cam = random_gaussians(300, 16, sh_k=1), camera()
    gs.features.mul_(torch.linspace(0.1, 5.0, 300, dtype=gs.features.dtype)[:, None])
    unit = gs.with_unit_features()
    assert unit.features_normalized and not gs.features_normalized
    assert torch.allclose(unit.features.norm(dim=-1), torch.ones(300, dtype=unit.features.dtype))
    ref = render(gs, cam, backend=backend, render_rgb=False)
    out = render(unit, cam, backend=backend, render_rgb=False)
    for name in ("features", "depth", "alpha"):
        assert torch.allclose(getattr(out, name), getattr(ref, name), rtol=1e-12,
                              atol=1e-12), name
    assert type(unit.select(torch.arange(10))) is FeatureGaussians


def test_gather_rows_equals_indexing_values_and_gradients():
    from stdloc.render.fused import gather_rows

    x = torch.randn(50, 3, 4, dtype=torch.float64, requires_grad=True)
    index = torch.tensor([7, 0, 49, 12, 3])
    assert torch.equal(gather_rows(x, index), x[index])
    g = torch.randn(5, 3, 4, dtype=torch.float64)
    (a,) = torch.autograd.grad(gather_rows(x, index), x, g)
    (b,) = torch.autograd.grad(x[index], x, g)
    assert torch.equal(a, b) and a[1].abs().sum() == 0
    assert torch.autograd.gradcheck(lambda t: gather_rows(t, index), (x,), eps=1e-6, atol=1e-8)
