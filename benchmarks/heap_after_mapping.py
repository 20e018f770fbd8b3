"""Queries localized after a training loop's retained heap, against a fresh process.

``stdloc demo`` and a bench map a scene and then localize its queries in one process; the
Gaussian stage's :func:`stdloc.heap.retained_heap` has set glibc's ``mallopt`` by then, which
turns glibc's dynamic mmap threshold off for good, so the threshold the block leaves decides
where every later large block comes from. Each run is its own interpreter:

* ``fresh``: no block, glibc's dynamic threshold;
* ``before`` / ``after``: the localizer loaded before / after a ``retained_heap`` block that
  allocates and frees three 40 MB tensors (as training does), the block ending at each
  ``--thresholds-kb`` (the mmap threshold; trim threshold twice it). 128 kB was the block's
  end state before issue 36, 32,768 kB (``stdloc.heap._AFTER``) is now.

It prints the median ms per query and the page faults of ``--repeats`` passes over
``--queries`` queries after one warm-up query, and writes JSON.

    python benchmarks/heap_after_mapping.py --map stdloc_demo/map --data stdloc_demo/data \\
        --json outputs/heap_after_mapping.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from stdloc.evaluate import write_json

_CHILD = """
import json, resource, sys, time
import numpy as np, torch
from stdloc.data import load_dataset
from stdloc.heap import _DEFAULTS, _glibc, _set, retained_heap
from stdloc.localize import Localizer
order, threshold, map_dir, data, num, repeats = sys.argv[1:7]


def block():
    with retained_heap():
        blocks = [torch.empty(10_000_000).fill_(1.0) for _ in range(3)]
        del blocks
    kb = int(threshold) * 1024
    _set(_glibc(), {**_DEFAULTS, -3: kb, -1: 2 * kb})  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD


if order == "before":
    localizer = Localizer.from_map(map_dir)
    block()
else:
    if order == "after":
        block()
    localizer = Localizer.from_map(map_dir)
frames = load_dataset(data).split("test")[:int(num)]
localizer.localize(frames[0].image_path, frames[0].camera)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
ms = []
for _ in range(int(repeats)):
    for f in frames:
        t0 = time.perf_counter()
        localizer.localize(f.image_path, f.camera)
        ms.append(1e3 * (time.perf_counter() - t0))
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"order": order, "threshold_kb": int(threshold),
                  "median_ms": float(np.median(ms)), "page_faults": faults,
                  "queries": len(ms)}))
"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True, help="the map's dataset (its queries)")
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--thresholds-kb", type=int, nargs="+", default=[128, 4096, 32768])
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    runs = [("fresh", 0)] + [(order, kb) for order in ("before", "after")
                             for kb in args.thresholds_kb]
    rows = []
    for order, kb in runs:
        out = subprocess.run([sys.executable, "-c", _CHILD, order, str(kb), str(args.map),
                              str(args.data), str(args.queries), str(args.repeats)],
                             capture_output=True, text=True, check=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
    fresh = rows[0]["median_ms"]
    print(f"{'localizer':<10} {'threshold':>10} {'median ms':>10} {'x fresh':>8} "
          f"{'page faults':>12}")
    for r in rows:
        kb = "dynamic" if r["order"] == "fresh" else f"{r['threshold_kb']} kB"
        print(f"{r['order']:<10} {kb:>10} {r['median_ms']:>10.1f} "
              f"{r['median_ms'] / fresh:>7.2f}x {r['page_faults']:>12,}")
    if args.json is not None:
        write_json(args.json, {"rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
