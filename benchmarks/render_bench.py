"""Rasterizer benchmark: forward and forward+backward time and peak memory per backend.

Scenes are Feature Gaussians initialised (as training starts) from points sampled on the
synthetic room's surfaces, seen from a mapping camera inside the room. Run::

    python benchmarks/render_bench.py --json outputs/render_bench.json

Prints a table; the JSON is ``{"rows": [{"backend", "n_gaussians", "width", "height",
"channels", "forward_s", "forward_backward_s", "peak_mem_mb"}], "machine": {...}}``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch

from stdloc.cameras import Camera
from stdloc.data.synthetic import SyntheticConfig, room_point_cloud, synthetic_cameras
from stdloc.gaussians import FeatureGaussians
from stdloc.render import render

CASES = [(20_000, 160, 120, 64), (50_000, 320, 240, 64), (100_000, 320, 240, 128)]


class PeakRSS:
    """Samples the process's resident memory in a thread; ``peak_mb`` above the start level."""

    def __init__(self, interval: float = 0.002) -> None:
        self.interval = interval
        self._page = os.sysconf("SC_PAGE_SIZE")

    def _rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self._page

    def __enter__(self) -> PeakRSS:
        gc.collect()
        self.base = self._rss()
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            time.sleep(self.interval)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())

    @property
    def peak_mb(self) -> float:
        return (self.peak - self.base) / 2**20


def bench_scene(n: int, width: int, height: int, feature_dim: int,
                device: str = "cpu") -> tuple[FeatureGaussians, Camera]:
    """Gaussians from ``n`` room-surface points and a mapping camera of the synthetic room."""
    config = SyntheticConfig(width=width, height=height, num_points=n)
    gaussians = FeatureGaussians.from_point_cloud(room_point_cloud(config),
                                                  feature_dim=feature_dim, sh_degree=3, seed=0)
    camera = synthetic_cameras(config)["train"][0]
    return gaussians.to(device), camera


def time_backend(gaussians: FeatureGaussians, camera: Camera, backend: str,
                 repeats: int) -> dict:
    """Median forward and forward+backward seconds (after one warm-up) and the peak resident
    memory above the level after warm-up (scene and first-use allocations excluded)."""
    params = gaussians.clone().requires_grad_(True)
    sync = torch.cuda.synchronize if params.device.type == "cuda" else (lambda: None)

    def step(backward: bool) -> float:
        sync()
        t0 = time.perf_counter()
        out = render(params, camera, backend=backend)
        if backward:
            (out.rgb.sum() + out.features.sum() + out.depth.sum()).backward()
        sync()
        return time.perf_counter() - t0

    step(True)  # warm-up (and native build / CUDA JIT)
    with torch.no_grad():
        fwd = [step(False) for _ in range(repeats)]
    if params.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        fb = [step(True) for _ in range(repeats)]
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        with PeakRSS() as mem:
            fb = [step(True) for _ in range(repeats)]
        peak = mem.peak_mb
    return {"forward_s": statistics.median(fwd), "forward_backward_s": statistics.median(fb),
            "peak_mem_mb": round(peak, 1)}


def run_isolated(spec: str, case: tuple[int, int, int, int], repeats: int) -> dict | None:
    """Time one backend on one case in a fresh process (so peak memory is its own)."""
    cmd = [sys.executable, __file__, "--worker", json.dumps({"spec": spec, "case": case,
                                                             "repeats": repeats})]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        print(f"skipping {spec}: {res.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def worker(job: dict) -> int:
    backend, _, device = job["spec"].partition("@")
    gaussians, camera = bench_scene(*job["case"], device or "cpu")
    print(json.dumps(time_backend(gaussians, camera, backend, job["repeats"])))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--backends", default=None,
                        help="comma-separated (default: every backend available here)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cases", default=None, help="e.g. 20000x160x120x64,50000x320x240x64")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return worker(json.loads(args.worker))

    cuda = torch.cuda.is_available()
    backends = args.backends.split(",") if args.backends else ["cpu", "torch"]
    if cuda and not args.backends:
        backends += ["torch@cuda", "gsplat@cuda"]
    cases = CASES
    if args.cases:
        cases = [tuple(int(v) for v in c.split("x")) for c in args.cases.split(",")]

    rows = []
    for n, w, h, d in cases:
        for spec in backends:
            res = run_isolated(spec, (n, w, h, d), args.repeats)
            if res is None:
                continue
            rows.append({"backend": spec, "n_gaussians": n, "width": w, "height": h,
                         "channels": 3 + d, **res})
            r = rows[-1]
            print(f"{spec:>12} {n:>7} {w}x{h} {3 + d:>4}ch  fwd {r['forward_s']:.3f} s  "
                  f"fwd+bwd {r['forward_backward_s']:.3f} s  peak {r['peak_mem_mb']:.0f} MB",
                  flush=True)

    print("\n| backend | gaussians | size | channels | forward s | fwd+bwd s | peak MB |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backend']} | {r['n_gaussians']} | {r['width']}x{r['height']} | "
              f"{r['channels']} | {r['forward_s']:.3f} | {r['forward_backward_s']:.3f} | "
              f"{r['peak_mem_mb']:.0f} |")
    machine = {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
               "platform": platform.platform(), "torch": torch.__version__,
               "cuda": torch.cuda.get_device_name() if cuda else None,
               "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows, "machine": machine}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
