"""Native CPU rasterizer: a C++ kernel with a hand-written backward, built on first use.

The kernel (``csrc/rasterize_cpu.cpp``) is compiled through torch's extension mechanism the
first time it is needed and cached by torch (``$TORCH_EXTENSIONS_DIR``, default
``~/.cache/torch_extensions``); later processes load the cached build in well under a second.
It implements exactly the compositing rules of :mod:`stdloc.render.torch_backend`.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import time
from pathlib import Path
from types import ModuleType

import torch

from stdloc.configs import env_switch
from stdloc.render.projection import Projected

__all__ = ["NativeBuildError", "bin_tiles_cpu", "load_extension", "native_available",
           "project_cpu", "rasterize_cpu"]

log = logging.getLogger(__name__)
_SOURCES = [Path(__file__).parent / "csrc" / name
            for name in ("rasterize_cpu.cpp", "project_cpu.cpp")]


class NativeBuildError(RuntimeError):
    """The native CPU kernel could not be compiled or loaded."""


#: Environment switch: ``0`` builds the native kernel without its AVX2/FMA path (the scalar
#: path, as on a CPU without them), e.g. to measure how much float rounding moves a result.
SIMD_ENV = "STDLOC_NATIVE_SIMD"


def _cpu_flags() -> list[str]:
    """``-mavx2 -mfma`` where this CPU has both (x86-64 Linux) and ``$STDLOC_NATIVE_SIMD`` is
    not ``0``, else nothing.

    They enable the kernel's AVX2 path for a row's alphas and let the compositing loops run
    8 floats wide (without them the same results come from the scalar path, slower, rounded
    differently). The flags are part of the build command, so on a machine whose CPU lacks
    them a cached build made elsewhere is rebuilt (ninja tracks the command), not loaded.
    """
    return ["-mavx2", "-mfma"] if env_switch(SIMD_ENV) and _has_avx2_fma() else []


@functools.lru_cache(maxsize=1)
def _has_avx2_fma() -> bool:
    """Whether /proc/cpuinfo lists both ``avx2`` and ``fma`` (False where it is unreadable)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines()
                  if line.startswith("flags")), [])
    return {"avx2", "fma"} <= set(flags)


def _compiler() -> str | None:
    """The C++ compiler torch's extension build would run (``$CXX``, else ``c++``), or None
    when it is not on the PATH."""
    return shutil.which(os.environ.get("CXX", "").strip() or "c++")


@functools.lru_cache(maxsize=2)
def _build(flags: tuple[str, ...]) -> ModuleType | NativeBuildError:
    """Compile (first use) or load the cached native kernel once per process and flag set;
    a failure is returned (and logged once), not raised, so that it is not retried."""
    from torch.utils import cpp_extension

    hint = "; rendering on the CPU falls back to the (slower) torch rasterizer"
    log.info("loading the native CPU rasterizer (compiled and cached on first use, ~1 min)")
    t0 = time.perf_counter()
    try:
        module = cpp_extension.load(
            # one cached build per flag set: switching SIMD on and off rebuilds nothing
            name="stdloc_rasterize_cpu" + ("" if flags else "_scalar"),
            sources=[str(p) for p in _SOURCES],
            extra_cflags=["-O3", "-fno-math-errno", "-fopenmp", *flags],
            extra_ldflags=["-fopenmp"],  # at::parallel_for is serial without OpenMP
            verbose=False,
        )
    except Exception as exc:  # no compiler, headers missing, ...
        if _compiler() is None:  # a cached build loads without one; a first build cannot
            err = NativeBuildError(
                "the native CPU rasterizer needs a C++ compiler at first use and none was "
                f"found ({os.environ.get('CXX') or 'c++'} is not on the PATH; install g++, or "
                "set $CXX)" + hint)
        else:
            err = NativeBuildError(
                f"could not build the native CPU rasterizer from {_SOURCES[0].parent}: {exc}. "
                "It needs a C++ compiler (g++) and ninja (`pip install ninja`)" + hint)
        log.warning("%s", err)
        return err
    log.info("native CPU rasterizer ready in %.1f s", time.perf_counter() - t0)
    return module


def load_extension() -> ModuleType:
    """Compile (first use) or load the cached native kernel; raises :class:`NativeBuildError`."""
    module = _build(tuple(_cpu_flags()))
    if isinstance(module, NativeBuildError):
        raise module
    return module


def native_available() -> bool:
    """Whether the native kernel can be built/loaded here (builds it if needed; a failure is
    logged once per process, with the reason)."""
    return not isinstance(_build(tuple(_cpu_flags())), NativeBuildError)


class _RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, ranges, tile_gaussians, background,
                width, height, tile_size):
        ext = load_extension()
        args = [t.contiguous() for t in (means2d, conics, colors, opacities)]
        out, t_final, last = ext.forward(*args, ranges, tile_gaussians, background.contiguous(),
                                         width, height, tile_size)
        ctx.save_for_backward(*args, ranges, tile_gaussians, background, out, t_final, last)
        ctx.size = (width, height, tile_size)
        return out, 1.0 - t_final

    @staticmethod
    def backward(ctx, g_out, g_alpha):
        means2d, conics, colors, opac, ranges, tiles, bg, out, t_final, last = ctx.saved_tensors
        g_out = torch.zeros_like(out) if g_out is None else g_out.contiguous()
        g_alpha = torch.zeros_like(t_final) if g_alpha is None else g_alpha.contiguous()
        grads = load_extension().backward(
            means2d, conics, colors, opac, ranges, tiles, bg.contiguous(), *ctx.size,
            out, t_final, last, g_out, g_alpha)
        return (*grads, None, None, None, None, None, None)


def rasterize_cpu(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    colors: torch.Tensor,
    opacities: torch.Tensor,
    tile_ranges: torch.Tensor,
    tile_gaussians: torch.Tensor,
    width: int,
    height: int,
    tile_size: int,
    background: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Native equivalent of :func:`stdloc.render.torch_backend.rasterize_torch` (same arguments).

    Returns:
        ``(image, alpha)``: # [H, W, C] and # [H, W].
    """
    if means2d.device.type != "cpu":
        raise ValueError(f"the native CPU rasterizer needs CPU tensors, got {means2d.device}")
    return _RasterizeCPU.apply(means2d, conics, colors, opacities, tile_ranges.long(),
                               tile_gaussians.long(), background, width, height, tile_size)


class _ProjectCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, w2c, K, settings):
        ext = load_extension()
        means2d, conics, depths, radii, rects = ext.project_forward(
            means, quats, scales, w2c, K, *settings)
        ctx.save_for_backward(means, quats, scales, w2c, K)
        ctx.settings = settings
        ctx.mark_non_differentiable(radii, rects)
        return means2d, conics, depths, radii, rects

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _g_radii, _g_rects):
        means, quats, scales, w2c, K = ctx.saved_tensors
        zeros = torch.zeros_like
        g_means2d = zeros(means[:, :2]) if g_means2d is None else g_means2d
        g_conics = zeros(means) if g_conics is None else g_conics
        g_depths = zeros(means[:, 0]) if g_depths is None else g_depths
        g_means, g_quats, g_scales = load_extension().project_backward(
            means, quats, scales, w2c, K, *ctx.settings, g_means2d, g_conics, g_depths)
        return g_means, g_quats, g_scales, None, None, None


def project_cpu(
    means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, K: torch.Tensor,
    w2c: torch.Tensor, width: int, height: int, *, near: float = 0.01, far: float = 1e10,
    eps2d: float = 0.3, tile_size: int = 16,
) -> Projected:
    """Native equivalent of :func:`stdloc.render.projection.project_gaussians` (same arguments;
    differentiable w.r.t. means, quats and scales, the camera is a constant)."""
    settings = (int(width), int(height), float(near), float(far), float(eps2d), int(tile_size))
    means2d, conics, depths, radii, rects = _ProjectCPU.apply(
        means, quats, scales, w2c.detach(), K.detach(), settings)
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    return Projected(means2d, conics, depths, radii, rects, tiles_x, tiles_y)


def bin_tiles_cpu(proj: Projected) -> tuple[torch.Tensor, torch.Tensor]:
    """Native equivalent of :func:`stdloc.render.projection.bin_tiles` (same output: one
    sort by depth, then a counting sort by tile). -> # [T + 1] int64, # [L] int64"""
    ranges, gaussians = load_extension().bin_tiles(
        proj.rects.to(torch.int32), proj.depths.detach(), proj.radii.to(torch.int32),
        proj.tiles_x, proj.tiles_y)
    return ranges, gaussians
