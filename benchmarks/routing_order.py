"""A chunked map's query order, paired: the routed photos first (``RoutingConfig.photos_first``,
the default) against the sparse stage first, on the same queries.

For each ``MAP=DATA`` pair (a chunked map and its dataset), both localizers are opened on the
map, warmed up on the first query, and every query (or ``--queries`` of them, spread over
the test split) is localized by each in turn. Prints, per map and order, the queries
localized, the median translation error (scene units x 1000) and time, and the photos-first
order's per-query wins / losses / ties and the seeded bootstrap 95 % interval of the ratio of
the medians against the sparse-first order (:func:`stdloc.bench.stats.paired_comparison`).

    python benchmarks/routing_order.py BUILDING_MAP=BUILDING_DATA --queries 30 \\
        --json order.json
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from stdloc.bench.stats import paired_comparison
from stdloc.data import load_dataset
from stdloc.geometry import pose_errors
from stdloc.localize import LocalizerConfig, RoutingConfig, open_localizer

ORDERS = {"sparse first": False, "photos first": True}


def _spread(queries: list, n: int) -> list:
    """``n`` queries spread over ``queries`` (all when ``n`` is 0), after the first (the
    warm-up's)."""
    if not n:
        return queries
    step = max(1, (len(queries) - 1) // n)
    return queries[1::step][:n]


def measure(map_dir: Path, data: Path, n: int) -> dict:
    """Both orders on ``n`` queries of ``data``: per order the per-query errors and times,
    and the paired comparison of photos first against sparse first."""
    queries = load_dataset(data).split("test")
    localizers = {name: open_localizer(map_dir, LocalizerConfig(
        routing=RoutingConfig(photos_first=first))) for name, first in ORDERS.items()}
    for loc in localizers.values():
        loc.localize(queries[0].image_path, queries[0].camera)
    rows: dict[str, dict[str, list[float]]] = {
        name: {"translation": [], "rotation_deg": [], "ms": []} for name in ORDERS}
    for frame in _spread(queries, n):
        for name, loc in localizers.items():
            t0 = time.perf_counter()
            result = loc.localize(frame.image_path, frame.camera)
            ms = 1e3 * (time.perf_counter() - t0)
            rot, trans = (pose_errors(result.w2c, frame.camera.w2c) if result.success
                          else (np.inf, np.inf))
            rows[name]["translation"].append(float(trans))
            rows[name]["rotation_deg"].append(float(rot))
            rows[name]["ms"].append(ms)
    comparison = paired_comparison(rows["photos first"], rows["sparse first"])
    return {"map": str(map_dir), "orders": rows, "photos_first_vs_sparse_first": comparison}


def _print(result: dict) -> None:
    print(f"\n{result['map']}")
    print("order | localized | median t (x1000) | median ms")
    print("---|---|---|---")
    for name, rows in result["orders"].items():
        t = np.asarray(rows["translation"])
        print(f"{name} | {int(np.isfinite(t).sum())} of {len(t)} | {1e3 * np.median(t):.3f} | "
              f"{np.median(rows['ms']):.0f}")
    c = result["photos_first_vs_sparse_first"]["translation"]
    lo, hi = c["ratio_ci95"]
    interval = "n/a" if lo is None else f"[{lo:.2f}, {hi:.2f}]"
    print(f"photos first vs sparse first, t: {c['wins']} wins / {c['losses']} losses / "
          f"{c['ties']} ties, ratio of medians {interval}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pairs", nargs="+", metavar="MAP=DATA")
    parser.add_argument("--queries", type=int, default=0,
                        help="queries per map, spread over the test split (0: all)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    results = []
    for pair in args.pairs:
        map_dir, _, data = pair.partition("=")
        results.append(measure(Path(map_dir), Path(data), args.queries))
        _print(results[-1])
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
