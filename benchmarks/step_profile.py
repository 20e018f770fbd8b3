"""Where a Feature-Gaussian training step spends its time, part by part.

Runs real training steps (:func:`stdloc.mapping.train._train_step`: render, losses,
backward, Adam, the densification hooks) under ``torch.profiler`` and splits each step into:

* projection, shading (SH colour + features), binning, forward raster (regions that
  :func:`stdloc.render.render` marks), the losses, Adam, the densification hooks (regions of
  the training step);
* backward raster and backward projection (the autograd nodes of the native kernels), and the
  rest of the backward (SH, normalisation, losses).

The Gaussians are a trained map's (``--map``), subsampled or duplicated with jitter to each
``--gaussians`` count and cut to each ``--dims`` feature width; the views are the map's
dataset's training views at each ``--edges`` longest edge. Each configuration's table row is
the mean over ``--steps`` steps after ``--warmup``. A densification event (every 100 steps in
the presets) is timed separately and amortised over its interval.

    python benchmarks/step_profile.py --map stdloc_demo/map --data stdloc_demo/data \\
        --json outputs/step_profile.json
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import sys
import time
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from stdloc.data import load_dataset
from stdloc.evaluate import write_json
from stdloc.gaussians import FeatureGaussians
from stdloc.heap import retained_heap
from stdloc.imageio import read_rgb
from stdloc.mapdir import load_map
from stdloc.mapping.checkpoint import TrainState
from stdloc.mapping.config import get_preset, learning_rates
from stdloc.mapping.densify import TrainableGaussians
from stdloc.mapping.strategy import DefaultDensification
from stdloc.mapping.train import _train_step
from stdloc.mapping.views import TrainView
from stdloc.threads import default_threads

#: Table columns: (label, profiler key, match the key as a prefix of an autograd node name).
PARTS = (
    ("projection", "render.projection"),
    ("shading", "render.shading"),
    ("binning", "render.binning"),
    ("raster fwd", "render.rasterize"),
    ("losses", "train.losses"),
    ("backward", "train.backward"),
    ("  raster bwd", "_RasterizeCPUBackward"),
    ("  projection bwd", "_ProjectCPUBackward"),
    ("adam", "train.adam"),
    ("densify hooks", "train.densify"),
)


def resample(gaussians: FeatureGaussians, count: int, dim: int,
             generator: torch.Generator) -> FeatureGaussians:
    """``count`` Gaussians of ``gaussians`` (a random subset, or copies with their means
    jittered by their scale) with the first ``dim`` feature channels."""
    n = len(gaussians)
    if count <= n:
        g = gaussians.select(torch.randperm(n, generator=generator)[:count])
    else:
        extra = torch.randint(0, n, (count - n,), generator=generator)
        copies = gaussians.select(extra)
        jitter = torch.randn(copies.means.shape, generator=generator)
        copies = dataclasses.replace(copies, means=copies.means
                                     + jitter * copies.scales)
        g = FeatureGaussians.cat([gaussians, copies])
    return dataclasses.replace(g, features=g.features[:, :dim].contiguous())


def _views(data: Path, edge: int) -> list[TrainView]:
    views = []
    for frame in load_dataset(data).split("train")[:16]:
        cam = frame.camera.with_longest_edge(edge)
        rgb = torch.from_numpy(read_rgb(frame.image_path).copy()).permute(2, 0, 1)[None].float()
        rgb = F.interpolate(rgb, size=(cam.height, cam.width), mode="area")
        views.append(TrainView(frame.name, cam, rgb[0].permute(1, 2, 0).round().to(torch.uint8),
                               Path(frame.image_path)))
    return views


def tile_pairs(gaussians: FeatureGaussians, views: list[TrainView]) -> float:
    """Mean (pixel, Gaussian) pairs a forward raster visits without early termination: each
    tile's list length times its pixels (an upper bound of the compositing work)."""
    from stdloc.render import camera_tensors
    from stdloc.render.cpu_backend import bin_tiles_cpu, project_cpu

    pairs = []
    with torch.no_grad():
        for view in views:
            cam = view.camera
            K, w2c = camera_tensors(cam, gaussians.means)
            proj = project_cpu(gaussians.means, gaussians.quats, gaussians.scales,
                               K, w2c, cam.width, cam.height)
            ranges, _ = bin_tiles_cpu(proj)
            pairs.append(float(ranges.diff().sum()) * 16 * 16)
    return sum(pairs) / len(pairs)


def floor_ms(pairs: float, channels: int, gflops: float) -> float:
    """Milliseconds of ``pairs`` alpha evaluations (about 12 flops) and ``channels`` blends
    (a multiply-add each) at ``gflops``."""
    return 1e3 * pairs * (12 + 2 * channels) / (gflops * 1e9)


def profile(gaussians: FeatureGaussians, views: list[TrainView], steps: int, warmup: int
            ) -> dict[str, float]:
    """Mean milliseconds per step of each part of :data:`PARTS`, the step, and one
    densification event."""
    # every step at the row's resolution: no coarse steps (a coarse step is the row at half
    # the edge)
    config = get_preset("cpu-quick", coarse_until=0)
    extent = 1.0
    model = TrainableGaussians(gaussians, learning_rates(config, extent))
    strategy = DefaultDensification(config)
    strategy.initialize_state(model)
    gen = torch.Generator().manual_seed(0)
    state = TrainState(config.densify_from + 1, model, strategy, gen, [], 0.0)
    dim = gaussians.feature_dim
    targets = [F.normalize(torch.randn(v.camera.height, v.camera.width, dim, generator=gen),
                           dim=-1) for v in views]
    # densification stays off in the measured steps (the step number is past densify_until)
    # except for the one event timed below; warm-up fills the allocator and the kernel cache
    state.step = config.densify_until + 1
    for i in range(warmup):
        _train_step(state, views[i % len(views)], targets[i % len(views)], 1, config, extent)
    activities = [torch.profiler.ProfilerActivity.CPU]
    t0 = time.perf_counter()
    with torch.profiler.profile(activities=activities) as prof:
        for i in range(steps):
            k = i % len(views)
            _train_step(state, views[k], targets[k], 1, config, extent)
    step_ms = 1e3 * (time.perf_counter() - t0) / steps
    # an autograd node is listed both bare and inside "autograd::engine::evaluate_function:
    # NODE", which includes it: keep the larger, never the sum
    totals: dict[str, float] = dict.fromkeys((key for _, key in PARTS), 0.0)
    for event in prof.key_averages():
        for key in totals:
            if event.key == key or event.key.endswith(": " + key):
                totals[key] = max(totals[key], event.cpu_time_total / 1e3 / steps)
    out = {label: totals[key] for label, key in PARTS}
    out["step (profiled)"] = step_ms
    # one densification event at the working count, amortised over its interval
    state.step = config.densify_from + config.densify_interval - 1
    t0 = time.perf_counter()
    _train_step(state, views[0], targets[0], 1, config, extent)
    out["densify event"] = 1e3 * (time.perf_counter() - t0) - step_ms
    out["densify event / interval"] = out["densify event"] / config.densify_interval
    return out


def _profile_as_training(gaussians: FeatureGaussians, views: list[TrainView],
                         args: argparse.Namespace) -> dict[str, float]:
    """:func:`profile` with the heap retained, as :func:`~stdloc.mapping.train.train_gaussians`
    runs its steps (``$STDLOC_RETAIN_HEAP=0``: glibc's defaults)."""
    with retained_heap():
        return profile(gaussians, views, args.steps, args.warmup)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", type=Path, required=True, help="a trained map (its Gaussians)")
    p.add_argument("--data", type=Path, required=True, help="its dataset (training views)")
    p.add_argument("--edges", type=int, nargs="+", default=[160, 320])
    p.add_argument("--gaussians", type=int, nargs="+", default=[50_000, 170_000])
    p.add_argument("--dims", type=int, nargs="+", default=[64, 16])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--gflops", type=float, default=None,
                   help="the machine's fp32 peak for the floor (default: cores x 32 flops "
                        "per cycle (2 AVX2 FMA ports) x 2.5 GHz)")
    p.add_argument("--json", type=Path, default=Path("outputs/step_profile.json"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(default_threads())
    gflops = args.gflops or torch.get_num_threads() * 32 * 2.5
    base = load_map(args.map).gaussians
    gen = torch.Generator().manual_seed(0)
    rows: list[dict[str, Any]] = []
    for edge in args.edges:
        views = _views(args.data, edge)
        for count, dim in itertools.product(args.gaussians, args.dims):
            g = resample(base, count, dim, gen)
            pairs = tile_pairs(g, views)
            row = {"edge": edge, "width": views[0].camera.width,
                   "height": views[0].camera.height, "gaussians": count, "feature_dim": dim,
                   "tile_pairs": pairs, "ms": _profile_as_training(g, views, args),
                   "raster_fwd_floor_ms": floor_ms(pairs, 3 + dim + 1, gflops)}
            rows.append(row)
            ms = row["ms"]
            print(f"{edge:4d} px, {count:7,d} G, D={dim:2d}: step {ms['step (profiled)']:6.1f} ms"
                  " | " + ", ".join(f"{label.strip()} {ms[label]:.1f}" for label, _ in PARTS)
                  + f", densify/interval {ms['densify event / interval']:.1f}"
                  + f" | pairs {pairs / 1e6:.1f} M, raster floor "
                  f"{row['raster_fwd_floor_ms']:.1f} ms", flush=True)
    write_json(args.json, {"threads": torch.get_num_threads(), "steps": args.steps,
                           "gflops_assumed": gflops, "rows": rows})
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
