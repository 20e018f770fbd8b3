"""The photo refinement's settings side by side: every query of each map localized with
each variant, paired against the first.

Each ``MAP=DATA`` pair is a map and its dataset (``DATA@K/N``: the queries of fold K of N,
:func:`stdloc.bench.folds.fold_scene`, for a map ``stdloc bench --folds N`` built); pairs
with the same ``--name`` are pooled. Each ``--variant NAME:KEY=VALUE,...`` sets
:class:`~stdloc.localize.photos.PhotoConfig` fields over the defaults (``default:`` for
none); the first is the baseline. Per scene and variant: the queries, the median
translation and rotation errors, how many localized, how many gave the baseline's pose
exactly, and the per-query wins / losses with the bootstrap 95 % interval of the ratio of
medians (:func:`stdloc.bench.stats.paired_comparison`). No map is built or changed.

    python benchmarks/photo_settings.py --variant default: \\
        --variant extent:distance_scale=extent \\
        --scene temple-ring TEMPLE_FOLD0=../shared/realdata/temple-ring@0/5 ... \\
        --scene demo DEMO_MAP=DEMO_DATA --json photo_settings.json
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.bench.folds import load_fold
from stdloc.bench.stats import paired_comparison
from stdloc.cli.common import photo_options
from stdloc.geometry import pose_errors
from stdloc.localize import LocalizerConfig, open_localizer


def _queries(spec: str):
    """``MAP=DATA[@K/N]`` -> (map directory, the query frames)."""
    map_dir, data = spec.split("=", 1)
    return Path(map_dir), load_fold(data).split("test")


def _variant(spec: str) -> tuple[str, LocalizerConfig]:
    """``NAME:KEY=VALUE,...`` -> (name, the localizer config)."""
    name, _, items = spec.partition(":")
    fields = [i for i in items.split(",") if i]
    return name, LocalizerConfig.from_options({"photos": photo_options(fields)})


def _localize(map_dir: Path, queries: list, config: LocalizerConfig) -> list[dict[str, Any]]:
    loc = open_localizer(map_dir, config)
    rows = []
    for q in queries:
        r = loc.localize(q.image_path, q.camera)
        rot, t = pose_errors(r.w2c, q.camera.w2c) if r.success else (np.inf, np.inf)
        rows.append({"name": q.name, "success": r.success, "translation": float(t),
                     "rotation_deg": float(rot),
                     "w2c": None if r.w2c is None else np.asarray(r.w2c).tolist()})
    return rows


def run(scenes: list[tuple[str, list[str]]], variants: list[str]) -> dict[str, Any]:
    configs = [_variant(v) for v in variants]
    out: dict[str, Any] = {}
    for name, specs in scenes:
        pairs = [_queries(s) for s in specs]
        rows = {v: [r for m, q in pairs for r in _localize(m, q, c)] for v, c in configs}
        base = rows[configs[0][0]]
        out[name] = {}
        for v, mine in rows.items():
            errors = {k: [r[k] for r in mine] for k in ("translation", "rotation_deg")}
            same = sum(a["success"] == b["success"] and a["w2c"] == b["w2c"]
                       for a, b in zip(mine, base, strict=True))
            out[name][v] = {
                "num_queries": len(mine), "localized": sum(r["success"] for r in mine),
                "median_t": float(np.median(errors["translation"])),
                "median_r": float(np.median(errors["rotation_deg"])), "same_poses": same,
                "paired": paired_comparison(errors, {k: [r[k] for r in base]
                                                     for k in errors}),
                "rows": mine}
    return out


def print_table(result: dict[str, Any]) -> None:
    print("| scene | variant | n | localized | median t | median R | same poses as the first | "
          "t wins / losses / ties, CI of the t ratio | R: same |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, variants in result.items():
        for v, s in variants.items():
            cells = []
            for key in ("translation", "rotation_deg"):
                c = s["paired"][key]
                lo, hi = c["ratio_ci95"]
                cells.append(f"{c['wins']}/{c['losses']}/{c['ties']}, [{lo:.2f}, {hi:.2f}]")
            print(f"| {name} | {v} | {s['num_queries']} | {s['localized']} | "
                  f"{s['median_t']:.5g} | {s['median_r']:.4f} | {s['same_poses']} | "
                  f"{cells[0]} | {cells[1]} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", nargs="+", action="append", required=True,
                   metavar=("NAME", "MAP=DATA"), help="a scene: its name, then its maps")
    p.add_argument("--variant", action="append", required=True,
                   help="NAME:KEY=VALUE,... (PhotoConfig fields; the first is the baseline)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    result = run([(s[0], s[1:]) for s in args.scene], args.variant)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, allow_nan=True))
    print_table(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
