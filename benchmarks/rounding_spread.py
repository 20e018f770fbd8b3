"""How far float rounding moves the test suite's accuracy figures: one map per variant.

The same inputs give the same map on one machine, but another CPU (AVX2/FMA or not, another
BLAS, another thread count) rounds differently, and a 1,000-step training run amplifies it.
Each variant below builds the tests' demo map (``tests/conftest.py``: the default synthetic
room, ``cpu-quick``) in a child process with its own environment and measures the figures
that ``tests/`` bounds:

* the evaluation of the 20 queries (``tests/test_localize.py``): sparse and dense medians and
  recalls;
* tracking from ground truth perturbed by 5 cm / 3 deg (``tests/test_tracking_resume.py``,
  six queries, seed 0) and the CLI's chained track over three queries from 3 cm / 2 deg
  (seed 1), with each prior's own error beside the tracked one;
* the map's query PSNR and feature cosine.

Variants (``--variant NAME`` picks; default all): ``base`` (2 torch threads, native kernel
with its AVX2 path where the CPU has it), ``threads1`` (1 thread), ``scalar`` (the native
kernel without AVX2/FMA: ``$STDLOC_NATIVE_SIMD=0``), ``torch`` (the torch rasterizer:
``$STDLOC_CPU_BACKEND=torch``). Prints one row per figure with its range over the variants
and writes JSON::

    python benchmarks/rounding_spread.py --work outputs/spread --json outputs/spread.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

VARIANTS: dict[str, dict[str, str]] = {
    "base": {"STDLOC_THREADS": "2"},
    "threads1": {"STDLOC_THREADS": "1", "OMP_NUM_THREADS": "1"},
    "scalar": {"STDLOC_THREADS": "2", "STDLOC_NATIVE_SIMD": "0"},
    "torch": {"STDLOC_THREADS": "2", "STDLOC_CPU_BACKEND": "torch"},
}


def _track_chain(loc, frames, prior: np.ndarray) -> list[dict[str, float]]:
    """``stdloc localize --track``: each frame's result is the next frame's prior."""
    from stdloc.geometry import pose_errors

    rows = []
    for frame in frames:
        prior_r, prior_t = pose_errors(prior, frame.camera.w2c)
        res = loc.localize(frame.image_path, frame.camera, prior_w2c=prior)
        r, t = pose_errors(res.w2c, frame.camera.w2c) if res.success else (np.inf, np.inf)
        rows.append({"prior_t": prior_t, "prior_r": prior_r, "t": t, "r": r,
                     "success": res.success, "reason": res.reason})
        if not res.success:
            break
        prior = res.w2c
    return rows


def measure(work: Path) -> dict[str, Any]:
    """Build the tests' demo map under ``work`` and measure the figures (module docstring)."""
    import torch

    from stdloc.data import load_dataset
    from stdloc.data.synthetic import SyntheticConfig, generate
    from stdloc.evaluate import evaluate_queries
    from stdloc.geometry import perturb_pose, pose_errors
    from stdloc.localize import Localizer
    from stdloc.mapdir import read_map_json
    from stdloc.mapping.pipeline import build_map, get_map_preset

    torch.set_num_threads(int(os.environ.get("STDLOC_THREADS", "2")))
    room = generate(work / "room", SyntheticConfig())
    t0 = time.perf_counter()
    map_dir = build_map(load_dataset(room), work / "map", get_map_preset("cpu-quick"),
                        progress=False)
    mapping_s = time.perf_counter() - t0
    queries = load_dataset(room).split("test")
    loc = Localizer.from_map(map_dir)
    _, summary = evaluate_queries(loc, queries, progress=False)
    rng = np.random.default_rng(0)
    track = []
    for frame in queries[:6]:
        prior = perturb_pose(frame.camera.w2c, 0.05, 3.0, rng)
        res = loc.localize(frame.image_path, frame.camera, prior_w2c=prior)
        track.append(pose_errors(res.w2c, frame.camera.w2c) if res.success else (np.inf,) * 2)
    chain_prior = perturb_pose(queries[0].camera.w2c, 0.03, 2.0, np.random.default_rng(1))
    metrics = read_map_json(map_dir)["stages"]["gaussians"].get("metrics", {})
    return {
        "mapping_s": mapping_s,
        "sparse": summary["sparse"], "dense": summary["dense"],
        "tracking_median_t": float(np.median([t for _, t in track])),
        "tracking_median_r": float(np.median([r for r, _ in track])),
        "tracking_success": int(np.isfinite([t for _, t in track]).sum()),
        "chain": _track_chain(loc, queries[:3], chain_prior),
        "metrics": {k: v for k, v in metrics.items() if isinstance(v, int | float)},
    }


def _figures(result: dict[str, Any]) -> dict[str, float]:
    s, d = result["sparse"], result["dense"]
    out = {
        "sparse median t (cm)": 100 * s["median_translation_error"],
        "sparse recall 5cm5deg": s["recall"]["5cm_5deg"],
        "dense median t (cm)": 100 * d["median_translation_error"],
        "dense median R (deg)": d["median_rotation_error_deg"],
        "dense recall 2cm2deg": d["recall"]["2cm_2deg"],
        "dense recall 5cm5deg": d["recall"]["5cm_5deg"],
        "tracking median t (cm)": 100 * result["tracking_median_t"],
        "tracking median R (deg)": result["tracking_median_r"],
    }
    for k, row in enumerate(result["chain"]):
        out[f"chain[{k}] prior t (cm)"] = 100 * row["prior_t"]
        out[f"chain[{k}] tracked t (cm)"] = 100 * row["t"]
    for key in ("query_psnr", "query_feature_cosine", "num_gaussians"):
        if key in result["metrics"]:
            out[key] = result["metrics"][key]
    return out


def _print_table(results: dict[str, dict[str, Any]]) -> None:
    figures = {name: _figures(r) for name, r in results.items()}
    names = list(figures)
    keys = list(dict.fromkeys(k for f in figures.values() for k in f))
    print(f"{'figure':<26}" + "".join(f"{n:>10}" for n in names) + f"{'spread':>10}")
    for key in keys:
        vals = [figures[n].get(key, float("nan")) for n in names]
        finite = [v for v in vals if np.isfinite(v)]
        spread = max(finite) - min(finite) if finite else float("nan")
        print(f"{key:<26}" + "".join(f"{v:>10.4g}" for v in vals) + f"{spread:>10.4g}")
    print(f"{'mapping (s)':<26}" + "".join(f"{results[n]['mapping_s']:>10.0f}" for n in names))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=Path("outputs/spread"))
    p.add_argument("--json", type=Path, default=Path("outputs/spread.json"))
    p.add_argument("--variant", action="append", choices=sorted(VARIANTS), default=None)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.child:
        result = measure(args.work / args.child)
        args.json.write_text(json.dumps(result, default=float))
        return 0
    results: dict[str, dict[str, Any]] = {}
    if args.json.exists():  # resumable: variants measured before are kept
        results = json.loads(args.json.read_text())
    for name in args.variant or list(VARIANTS):
        if name in results:
            continue
        out = args.work / f"{name}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, **VARIANTS[name]}
        subprocess.run([sys.executable, __file__, "--work", str(args.work), "--json",
                        str(out), "--child", name], env=env, check=True)
        results[name] = json.loads(out.read_text())
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1, default=float))
        print(f"{name}: done in {results[name]['mapping_s']:.0f} s of mapping", flush=True)
    _print_table(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
