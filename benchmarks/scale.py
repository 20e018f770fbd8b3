"""Mapping and localization cost as the number of mapping views grows (Linux: reads /proc).

For each view count (default 200, 1,000 and 2,000) the synthetic room is generated at
320x240 with 10 queries (under ``--work``, reused) and mapped in a fresh child process with
``stdloc map DATA MAP --preset cpu-quick --longest-edge 320 --set steps=100 --set
coarse_until=0 --set densify_until=50`` (a short Gaussian training, so the run stays short
while every view is loaded, extracted, scored and described). A thread in the child samples
its resident memory every 20 ms and closes a stage's window when the stage's record appears
in ``map.json``, so each stage gets its own wall time and peak RSS (the Gaussian stage's
includes the feature targets it computes first). RSS counts the pages of memory-mapped files
that were read (the photos stage's scratch files, ``photos.npz``), which the kernel drops
under memory pressure; the anonymous part (``RssAnon``) is what the process itself holds.

With ``--chunks auto|N`` the map is a chunked map (``stdloc map --chunks``): the child's
windows are then one per chunk (closed when the chunk's photos stage is complete), and the
table gives the slowest chunk, the largest chunk's peak and the whole process's peak RSS.

A second child loads the map (``open_localizer``: its RSS after loading) and localizes
``--real-queries`` real queries (default 10, spread over the test split), each twice in a
row (first use, when a chunked map may load the query's chunk, then "again" with it in
memory), and one uniform-noise image of the same size, after a warm-up query, with the
kernel's peak-RSS counter reset before each (``/proc/self/clear_refs``): per-query ms (the
table's real figures are the medians of the localized ones) and the peak RSS above the RSS
before the query.
``--queries-only`` reruns that child on the maps already built.

    python benchmarks/scale.py --work outputs/scale --json outputs/scale.json
    python benchmarks/scale.py --views 200 --pythonpath OLD_CHECKOUT/src   # an older tree
    python benchmarks/scale.py --views 1000 2000 --photos-only   # only the photos stage again
    python benchmarks/scale.py --views 2000 --rooms 4 5 --chunks auto   # a chunked building
    python benchmarks/scale.py --views 10000 --rooms 10 10 --chunks auto --resume  # continue
    python benchmarks/scale.py --views 10000 --rooms 10 10 --chunks auto \
        --set chunks.max_depth_ratio=inf  # every point a view sees (far points not thinned)

The dataset is generated with every usable CPU (``generate(..., workers=...)``) and resumes
where an interrupted generation stopped; ``--resume`` keeps the map an interrupted mapping
left, so a run longer than one sitting can be finished in several (the timings of the
sittings are then not comparable with each other; memory is).

Prints one table row per view count and writes the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

MAP_CHILD = r"""
import json, sys, threading, time
from pathlib import Path

def rss():
    out = {}
    for line in open("/proc/self/status"):
        key = line.split(":")[0]
        if key in ("VmRSS", "RssAnon"):
            out[key] = int(line.split()[1]) * 1024
    return out["VmRSS"], out["RssAnon"]

data, out, *args = sys.argv[1:]
windows, done = [], threading.Event()
log = Path(out).parent / (Path(out).name + ".windows.jsonl")  # kept across --resume runs

def sample():
    def finished(map_json):
        try:
            stages = json.loads(map_json.read_text()).get("stages", {})
        except (OSError, ValueError):
            return set()
        return {k for k, v in stages.items() if v.get("status") == "complete"}

    def complete():
        if "--chunks" not in args:  # one map: a window per stage
            return finished(Path(out) / "map.json")
        # a chunked map: a window per chunk, closed when its photos stage is complete
        return {p.parent.name for p in (Path(out) / "chunks").glob("*/map.json")
                if "photos" in finished(p)}

    start, peak, anon, seen = time.perf_counter(), 0, 0, complete()
    while not done.is_set():
        now_rss, now_anon = rss()
        peak, anon = max(peak, now_rss), max(anon, now_anon)
        for name in sorted(complete() - seen):
            seen.add(name)
            now = time.perf_counter()
            windows.append({"stage": name, "wall_s": now - start, "peak_rss": peak,
                            "peak_anon": anon})
            with open(log, "a") as f:
                f.write(json.dumps(windows[-1]) + "\n")
            start, (peak, anon) = now, rss()
        time.sleep(0.02)

thread = threading.Thread(target=sample, daemon=True)
thread.start()
from stdloc.cli import main
t0 = time.perf_counter()
code = main(["map", data, out, *args])
wall = time.perf_counter() - t0
time.sleep(0.1)
done.set()
thread.join()
import resource
print(json.dumps({"code": code, "wall_s": wall, "windows": windows,
                  "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""

QUERY_CHILD = r"""
import json, sys, time
import numpy as np

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024

def reset_peak():
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")

map_dir, data, num_real = sys.argv[1], sys.argv[2], int(sys.argv[3])
from stdloc.data import load_dataset
from stdloc.localize import open_localizer
base = status("VmRSS")
loc = open_localizer(map_dir)
loaded = status("VmRSS")
queries = load_dataset(data).split("test")
loc.localize(queries[0].image_path, queries[0].camera)  # warm-up
rows = []
noise = np.random.default_rng(0).integers(0, 256, (queries[0].camera.height,
                                                   queries[0].camera.width, 3), dtype=np.uint8)
step = max(1, (len(queries) - 1) // num_real)  # spread over the rooms of a building
real = queries[1::step][:num_real]
# each real query twice in a row: first use (its chunk may load), then in memory ("again")
for name, image, cam in [(k, q.image_path, q.camera) for q in real for k in ("real", "again")
                         ] + [("noise", noise, queries[0].camera)]:
    before = status("VmRSS")
    reset_peak()
    t0 = time.perf_counter()
    result = loc.localize(image, cam)
    ms = 1e3 * (time.perf_counter() - t0)
    rows.append({"kind": name, "ms": ms, "success": result.success, "chunk": result.chunk,
                 "reason": result.reason[:200], "extra_peak_rss": status("VmHWM") - before})
print(json.dumps({"rss_before_load": base, "rss_after_load": loaded, "queries": rows,
                  "rss_after_queries": status("VmRSS")}))
"""

#: cpu-quick cut to 100 steps, as every scale table in docs/tuning.md was measured
MAP_ARGS = ["--preset", "cpu-quick", "--longest-edge", "320", "--set", "steps=100", "--set",
            "coarse_until=0", "--set", "densify_until=50", "--no-progress"]


def _dataset(work: Path, num_views: int, rooms: tuple[int, int] = (1, 1)) -> Path:
    from stdloc.data.synthetic import SyntheticConfig, generate
    from stdloc.threads import usable_cpus

    if rooms == (1, 1):
        return generate(work / f"room_{num_views}",
                        SyntheticConfig(width=320, height=240, num_train=num_views,
                                        num_test=10), workers=usable_cpus())
    return generate(work / f"building_{rooms[0]}x{rooms[1]}_{num_views}",
                    SyntheticConfig(width=320, height=240, num_train=num_views,
                                    num_test=10 * rooms[0] * rooms[1], rooms=rooms),
                    workers=usable_cpus())


def _child(code: str, args: list[str], pythonpath: str | None) -> dict[str, Any]:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join([pythonpath, env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env=env, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else
                f"exit {proc.returncode}", "returncode": proc.returncode}
    return json.loads(lines[-1])


def _files(map_dir: Path) -> dict[str, int]:
    """Bytes per file name (a chunked map's: summed over its chunks, and its own files)."""
    sizes: dict[str, int] = {}
    for p in sorted(map_dir.rglob("*")):
        if p.is_file():
            sizes[p.name] = sizes.get(p.name, 0) + p.stat().st_size
    return sizes


def _drop_photos(map_dir: Path) -> None:
    """Remove the photos stage of a map (its record and file), so a build reruns it alone."""
    meta = json.loads((map_dir / "map.json").read_text())
    meta.get("stages", {}).pop("photos", None)
    (map_dir / "map.json").write_text(json.dumps(meta, indent=2))
    (map_dir / "photos.npz").unlink(missing_ok=True)


def run_one(work: Path, num_views: int, pythonpath: str | None,
            photos_only: bool = False, rooms: tuple[int, int] = (1, 1),
            chunks: list[str] | None = None, num_real: int = 10,
            queries_only: bool = False, resume: bool = False,
            sets: list[str] | None = None) -> dict[str, Any]:
    """Generate, map and query the room (or building) of ``num_views`` views; the
    measurements (``photos_only``: rebuild only the photos stage of the map already there;
    ``chunks``: ``stdloc map``'s chunk flags, e.g. ``["--chunks", "auto"]``; ``num_real``:
    real queries, spread over the test split; ``queries_only``: the map already there, the
    mapping row from ``previous``; ``resume``: continue the map an interrupted run left,
    with the windows it had closed; ``sets``: more ``stdloc map`` flags, ``["--set",
    "KEY=VALUE", ...]``)."""
    data = _dataset(work, num_views, rooms)
    map_dir = work / (f"map_{data.name}" + ("_chunked" if chunks else ""))
    if queries_only:
        mapping = json.loads((map_dir / "mapping_row.json").read_text())
    else:
        log = map_dir.with_name(map_dir.name + ".windows.jsonl")
        if photos_only:
            _drop_photos(map_dir)
        elif not resume:
            shutil.rmtree(map_dir, ignore_errors=True)
            log.unlink(missing_ok=True)
        mapping = _child(MAP_CHILD, [str(data), str(map_dir), *MAP_ARGS, *(chunks or []),
                                      *(sets or [])],
                         pythonpath)
        if resume and "windows" in mapping:
            mapping = _with_earlier_windows(mapping, log)
    row: dict[str, Any] = {"views": num_views, "chunked": bool(chunks), "mapping": mapping}
    if "error" in mapping or mapping.get("code"):
        return row
    (map_dir / "mapping_row.json").write_text(json.dumps(mapping))
    row["files"] = _files(map_dir)
    row["query"] = _child(QUERY_CHILD, [str(map_dir), str(data), str(num_real)], pythonpath)
    return row


def _with_earlier_windows(mapping: dict[str, Any], log: Path) -> dict[str, Any]:
    """A resumed run's mapping row with the windows the earlier runs closed (``log``, one
    JSON window a line, this run's last): the whole map's windows, and its wall time as
    their sum plus this run's time after its last window. A window cut by an interruption
    is not in the log; its chunk's time before the interruption is not counted."""
    every = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    mine = len(mapping["windows"])
    earlier = every[:len(every) - mine]
    tail = mapping["wall_s"] - sum(w["wall_s"] for w in mapping["windows"])
    return {**mapping, "windows": earlier + mapping["windows"], "runs_resumed": 1,
            "wall_s": sum(w["wall_s"] for w in every) + max(tail, 0.0)}


def _mb(n: float | None) -> str:
    return "-" if n is None else f"{n / 2**20:,.0f}"


def print_table(rows: list[dict[str, Any]]) -> None:
    head = ("views", "stage s (peak RSS MB, of it anonymous)", "map s", "files MB",
            "loaded RSS MB", "real ms, first use (median of the localized)",
            "real ms, again", "noise ms", "noise +peak MB")
    print(" | ".join(head))
    for r in rows:
        m = r["mapping"]
        if "error" in m or m.get("code"):
            print(f"{r['views']} | failed: {m.get('error', m.get('code'))}")
            continue
        windows = m["windows"]
        if r.get("chunked"):  # one window per chunk: the slowest and the largest
            slow = max(windows, key=lambda w: w["wall_s"])
            big = max(windows, key=lambda w: w["peak_rss"])
            stages = (f"{len(windows)} chunks, slowest {slow['wall_s']:.0f} s, peak "
                      f"{_mb(big['peak_rss'])} ({_mb(big.get('peak_anon'))}), process peak "
                      f"{_mb(m['peak_rss'])}")
        else:
            stages = ", ".join(f"{w['stage']} {w['wall_s']:.0f} ({_mb(w['peak_rss'])}, "
                               f"{_mb(w.get('peak_anon'))})" for w in windows)
        files = ", ".join(f"{k} {_mb(v)}" for k, v in r["files"].items())
        q = r["query"]
        if "error" in q:
            print(f"{r['views']} | {stages} | {m['wall_s']:.0f} | {files} | query failed: "
                  f"{q['error']}")
            continue
        real = [x for x in q["queries"] if x["kind"] == "real"]
        noise = next(x for x in q["queries"] if x["kind"] == "noise")
        print(f"{r['views']} | {stages} | {m['wall_s']:.0f} | {files} | "
              f"{_mb(q['rss_after_load'])} ({_mb(q.get('rss_after_queries'))} after) | "
              f"{_median_ok(q, 'real'):.0f} ({sum(x['success'] for x in real)} of {len(real)} "
              f"localized) | {_median_ok(q, 'again'):.0f} | {noise['ms']:.0f} | "
              f"{_mb(noise['extra_peak_rss'])}")


def _median_ok(q: dict[str, Any], kind: str) -> float:
    """The median ms of the localized queries of ``kind`` (nan if none)."""
    ok = sorted(x["ms"] for x in q["queries"] if x["kind"] == kind and x["success"])
    return ok[len(ok) // 2] if ok else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--views", type=int, nargs="+", default=[200, 1000, 2000])
    p.add_argument("--work", type=Path, default=Path("outputs/scale"))
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--rooms", type=int, nargs=2, default=(1, 1), metavar=("ROWS", "COLS"),
                   help="a synthetic building of ROWS x COLS rooms (10 queries per room) "
                        "instead of the single room")
    p.add_argument("--chunks", default=None, metavar="auto|N",
                   help="map a chunked map (stdloc map --chunks)")
    p.add_argument("--chunk-views", type=int, default=None,
                   help="views per chunk of --chunks auto")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="one more mapping setting for stdloc map, repeatable (e.g. "
                        "chunks.max_depth_ratio=inf)")
    p.add_argument("--real-queries", type=int, default=10,
                   help="real queries localized (spread over the test split)")
    p.add_argument("--queries-only", action="store_true",
                   help="only the query child, on the maps already under --work")
    p.add_argument("--photos-only", action="store_true",
                   help="rebuild only the photos stage of the maps already under --work")
    p.add_argument("--resume", action="store_true",
                   help="continue the map an interrupted run left under --work (chunks "
                        "finished stay; every chunk's window is kept in MAP.windows.jsonl)")
    p.add_argument("--pythonpath", default=None,
                   help="prepended to the children's PYTHONPATH (measure another source tree)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s",
                        datefmt="%H:%M:%S")
    chunks = None
    if args.chunks:
        chunks = ["--chunks", args.chunks]
        if args.chunk_views:
            chunks += ["--chunk-views", str(args.chunk_views)]
    sets = [arg for item in args.set for arg in ("--set", item)]
    rows = []
    for n in args.views:
        logging.info("views %d", n)
        rows.append(run_one(args.work, n, args.pythonpath, args.photos_only,
                            tuple(args.rooms), chunks, args.real_queries, args.queries_only,
                            args.resume, sets))
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=2))
    print_table(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
