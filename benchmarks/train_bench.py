"""Feature Gaussian training benchmark: the cpu-quick preset on the demo synthetic room.

Generates the default synthetic room (:class:`~stdloc.data.synthetic.SyntheticConfig`: 60 train
+ 20 query views at 160x120, 20k points) unless ``--data`` names one, trains a map with a
preset and reports wall time, steps/s, peak memory, Gaussian count and the held-out metrics
(query PSNR, rendered-vs-extracted feature cosine) against the acceptance targets of the
cpu-quick preset (<= 5 min, >= 25 dB, >= 0.80). Run::

    python benchmarks/train_bench.py --json outputs/train_bench.json

The JSON is ``{"result": {...}, "targets": {...}, "pass": bool, "machine": {...}}``. Other
processes sharing the CPU slow training down; the load averages before and after are recorded.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from stdloc.data.synthetic import SyntheticConfig, generate
from stdloc.mapdir import load_map
from stdloc.mapping import get_preset, train_gaussians_from_dir

TARGETS = {"wall_seconds_max": 300.0, "query_psnr_min": 25.0, "feature_cosine_min": 0.80}


def _peak_rss_mb() -> float:
    """Peak resident memory of this process so far (ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(data: Path, map_dir: Path, preset: str, overrides: dict[str, Any],
        progress: bool) -> dict[str, Any]:
    """Train one map and collect the numbers."""
    config = get_preset(preset, **overrides)
    load_before = os.getloadavg()
    rss_before = _peak_rss_mb()
    t0 = time.perf_counter()
    train_gaussians_from_dir(data, map_dir, config, progress=progress)
    wall = time.perf_counter() - t0
    metrics = load_map(map_dir, load_gaussians=False).stage("gaussians")["metrics"]
    return {
        "preset": preset,
        "overrides": overrides,
        "steps": metrics["steps"],
        "wall_seconds": wall,
        "train_loop_seconds": metrics["train_seconds"],
        "feature_extraction_seconds": metrics["feature_extraction_seconds"],
        "eval_seconds": metrics["eval_seconds"],
        "steps_per_second": metrics["steps"] / metrics["train_seconds"],
        "peak_rss_mb": _peak_rss_mb(),
        "peak_rss_mb_before_training": rss_before,
        "num_gaussians": metrics["num_gaussians"],
        "query_psnr": metrics["query_psnr"],
        "query_feature_cosine": metrics["query_feature_cosine"],
        "query_feature_cosine_all_pixels": metrics["query_feature_cosine_all_pixels"],
        "train_psnr": metrics["train_psnr"],
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
    }


def _passes(result: dict[str, Any]) -> bool:
    cos = result["query_feature_cosine"]
    return (result["wall_seconds"] <= TARGETS["wall_seconds_max"]
            and (result["query_psnr"] or 0.0) >= TARGETS["query_psnr_min"]
            and cos is not None and cos >= TARGETS["feature_cosine_min"])


def _table(result: dict[str, Any]) -> str:
    rows = [
        ("preset", result["preset"], ""),
        ("steps", result["steps"], ""),
        ("wall time", f"{result['wall_seconds']:.1f} s",
         f"<= {TARGETS['wall_seconds_max']:.0f} s"),
        ("  train loop", f"{result['train_loop_seconds']:.1f} s", ""),
        ("  feature extraction", f"{result['feature_extraction_seconds']:.1f} s", ""),
        ("  evaluation", f"{result['eval_seconds']:.1f} s", ""),
        ("steps/s", f"{result['steps_per_second']:.2f}", ""),
        ("peak RSS", f"{result['peak_rss_mb']:.0f} MB", ""),
        ("Gaussians", result["num_gaussians"], ""),
        ("query PSNR", f"{result['query_psnr']:.2f} dB", f">= {TARGETS['query_psnr_min']} dB"),
        ("query feature cosine (alpha>0.5)", f"{result['query_feature_cosine']:.3f}",
         f">= {TARGETS['feature_cosine_min']}"),
        ("query feature cosine (all px)", f"{result['query_feature_cosine_all_pixels']:.3f}",
         ""),
        ("train PSNR", f"{result['train_psnr']:.2f} dB", ""),
        ("load avg before / after", " / ".join(
            ", ".join(f"{x:.2f}" for x in result[k])
            for k in ("load_average_before", "load_average_after")), ""),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [f"{name:<{width}}  {value!s:<22} {target}" for name, value, target in rows]
    lines.append(f"{'acceptance':<{width}}  {'PASS' if _passes(result) else 'FAIL'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, help="dataset dir (default: generate the room)")
    parser.add_argument("--map-dir", type=Path, help="where to write the map (default: temp)")
    parser.add_argument("--preset", default="cpu-quick")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                        help="config override, e.g. --set steps=500 (value parsed as JSON)")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--progress", action="store_true", help="show progress bars")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    with tempfile.TemporaryDirectory(prefix="stdloc-train-bench-") as tmp:
        data = args.data or generate(Path(tmp) / "room", SyntheticConfig())
        map_dir = args.map_dir or Path(tmp) / "map"
        result = run(data, map_dir, args.preset, overrides, args.progress)
    print(_table(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        machine = {"platform": platform.platform(), "python": sys.version.split()[0],
                   "torch": torch.__version__, "cpu_count": os.cpu_count(),
                   "torch_threads": torch.get_num_threads()}
        args.json.write_text(json.dumps({"result": result, "targets": TARGETS,
                                         "pass": _passes(result), "machine": machine},
                                        indent=2) + "\n")
    return 0 if _passes(result) else 1


if __name__ == "__main__":
    sys.exit(main())
