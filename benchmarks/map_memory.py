"""Peak memory and time per step of ``stdloc map`` as the number of mapping views grows.

For each view count (default 100, 400 and 1,600) the synthetic room is generated at 320x240
(under ``--work``, reused) and mapped in a fresh child process (all three stages, the
``cpu-quick`` preset with ``--steps`` Gaussian steps and ``--detector-steps`` detector
steps, so the run stays short while every view is loaded, extracted, scored and used). The
child reports its own peak RSS (``ru_maxrss``; the on-disk feature cache is not in it), peak
CUDA memory where present, and the stage times from ``map.json``. Prints a table with the RSS
ratio to the smallest view count and writes JSON rows.

    python benchmarks/map_memory.py --work outputs/map_memory --json outputs/map_memory.json
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

CHILD = r"""
import json, resource, sys, time, torch
from stdloc.mapping.pipeline import MapConfig, build_map, get_map_preset
from stdloc.data import load_dataset
import dataclasses
data, out, steps, det_steps, device = sys.argv[1:6]
preset = get_map_preset("cpu-quick", steps=int(steps), checkpoint_every=0, longest_edge=320)
config = MapConfig(preset.gaussians, preset.landmarks,
                   dataclasses.replace(preset.detector, steps=int(det_steps)))
t0 = time.perf_counter()
build_map(load_dataset(data), out, config, progress=False, device=device, force=True)
meta = json.load(open(out + "/map.json"))["stages"]
cuda = torch.cuda.max_memory_allocated() if torch.cuda.is_available() else None
print(json.dumps({"peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                  "peak_cuda_bytes": cuda, "wall_s": time.perf_counter() - t0,
                  "gaussians": meta["gaussians"]["metrics"],
                  "landmarks_s": meta["landmarks"]["metrics"]["seconds"],
                  "detector_s": meta.get("detector", {}).get("metrics", {}).get("seconds"),
                  "photos_s": meta.get("photos", {}).get("metrics", {}).get("seconds")}))
"""


def _dataset(work: Path, num_views: int) -> Path:
    from stdloc.data.synthetic import SyntheticConfig, generate

    return generate(work / f"room_{num_views}",
                    SyntheticConfig(width=320, height=240, num_train=num_views, num_test=10))


def run_one(data: Path, map_dir: Path, steps: int, detector_steps: int,
            device: str) -> dict[str, Any]:
    """Map ``data`` in a child process; its measurements."""
    proc = subprocess.run([sys.executable, "-c", CHILD, str(data), str(map_dir), str(steps),
                           str(detector_steps), device], capture_output=True, text=True,
                          check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"mapping {data} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, nargs="+", default=[100, 400, 1600])
    p.add_argument("--steps", type=int, default=100, help="Gaussian training steps")
    p.add_argument("--detector-steps", type=int, default=50)
    p.add_argument("--device", default="cpu")
    p.add_argument("--work", type=Path, default=Path("outputs/map_memory"))
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    rows = []
    for n in sorted(args.views):
        t0 = time.perf_counter()
        data = _dataset(args.work, n)
        logging.info("%d views: dataset ready in %.0f s", n, time.perf_counter() - t0)
        r = run_one(data, args.work / f"map_{n}", args.steps, args.detector_steps, args.device)
        g = r["gaussians"]
        rows.append({"num_views": n, "resolution": "320x240", "device": args.device,
                     "peak_rss_mb": r["peak_rss_bytes"] / 2**20,
                     "peak_cuda_mb": (None if r["peak_cuda_bytes"] is None
                                      else r["peak_cuda_bytes"] / 2**20),
                     "seconds_per_step": g["train_seconds"] / g["steps"],
                     "steps": g["steps"], "num_gaussians": g["num_gaussians"],
                     "feature_extraction_s": g["feature_extraction_seconds"],
                     "landmarks_s": r["landmarks_s"], "detector_s": r["detector_s"],
                     "wall_s": r["wall_s"]})
        logging.info("%d views: %s", n, json.dumps(rows[-1]))
    base = rows[0]["peak_rss_mb"]
    print(f"{'views':>6} {'peak RSS MB':>12} {'x smallest':>10} {'s/step':>8} "
          f"{'extract s':>9} {'landmarks s':>11} {'detector s':>10} {'wall s':>7}")
    for r in rows:
        r["rss_ratio"] = r["peak_rss_mb"] / base
        print(f"{r['num_views']:>6} {r['peak_rss_mb']:>12.0f} {r['rss_ratio']:>10.2f} "
              f"{r['seconds_per_step']:>8.3f} {r['feature_extraction_s']:>9.0f} "
              f"{r['landmarks_s']:>11.0f} {r['detector_s'] or 0:>10.0f} {r['wall_s']:>7.0f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
