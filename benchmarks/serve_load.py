"""Load on ``stdloc serve``: N concurrent clients x M requests against a local server.

Starts ``stdloc serve MAP`` in a subprocess on a free loopback port (127.0.0.1 only), computes
every query's expected pose in this process with the same :class:`~stdloc.localize.Localizer`
settings, then for each client count sends the requests (round-robin over the queries, each
client its own ``httpx.Client``). A 503 is the documented overload answer: the client waits
its ``Retry-After`` (capped at ``--max-retry-wait``) and sends again; it is counted, not an
error. Bounded: at most ``--requests`` per run and ``--max-seconds`` per run.

Per run: throughput (completed requests / s), latency p50/p95/p99 (of the completed request,
retries included), answers by HTTP status, errors other than 503, whether every response's
pose matched its own request's expected pose, the server's RSS before the run, after request
100 and at the end.

    python benchmarks/serve_load.py --map stdloc_demo/map --data stdloc_demo/room \\
        --runs 1:100 4:200 16:400 --json outputs/serve_load.json

With ``--ray N [N ...]`` the same runs go to ``stdloc serve --ray --replicas N`` (a local Ray
instance), once per replica count, side by side in one table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from stdloc.data import load_dataset
from stdloc.evaluate import write_json
from stdloc.localize import DenseConfig, Localizer, LocalizerConfig
from stdloc.service.serve import launch_local, stop

KEY = "serve-load-benchmark-key"


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _matches(answer: dict[str, Any], expected: np.ndarray | None) -> bool:
    if expected is None or answer.get("w2c") is None:
        return expected is None and answer.get("w2c") is None
    return bool(np.allclose(np.asarray(answer["w2c"]), expected, atol=1e-6))


def run_load(url: str, pid: int, queries: list[dict[str, Any]], clients: int, requests: int,
             max_seconds: float, max_retry_wait: float) -> dict[str, Any]:
    """One run: ``clients`` threads share ``requests`` requests; returns its record."""
    counter = itertools.count()
    lock = threading.Lock()
    latencies: list[float] = []
    statuses: Counter[int] = Counter()
    errors: Counter[str] = Counter()
    mismatched: list[str] = []
    rss = {"before": _rss_mb(pid)}
    done = [0]
    t_end = time.monotonic() + max_seconds

    def client() -> None:
        with httpx.Client(base_url=url, headers={"X-API-Key": KEY}, timeout=120) as http:
            while time.monotonic() < t_end:
                i = next(counter)
                if i >= requests:
                    return
                q = queries[i % len(queries)]
                t0 = time.perf_counter()
                while time.monotonic() < t_end:
                    r = http.post(q["route"], data={"intrinsics": q["intrinsics"]},
                                  files={"image": (q["filename"], q["bytes"], "image/png")})
                    with lock:
                        statuses[r.status_code] += 1
                    if r.status_code != 503:
                        break
                    time.sleep(min(float(r.headers.get("retry-after", 1)), max_retry_wait))
                latency = time.perf_counter() - t0
                with lock:
                    if r.status_code == 200:
                        latencies.append(latency)
                        if not _matches(r.json(), q["expected"]):
                            mismatched.append(q["filename"])
                    elif r.status_code != 503:
                        errors[f"{r.status_code} {r.json().get('error', {}).get('code')}"] += 1
                    done[0] += 1
                    if done[0] == 100:
                        rss["after_100"] = _rss_mb(pid)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    rss["end"] = _rss_mb(pid)
    lat = np.asarray(latencies) * 1e3

    def pct(q: float) -> float | None:
        return float(np.percentile(lat, q)) if lat.size else None

    return {"clients": clients, "requests": requests, "completed": len(latencies),
            "wall_s": wall, "throughput_rps": len(latencies) / wall if wall else None,
            "p50_ms": pct(50), "p95_ms": pct(95), "p99_ms": pct(99),
            "answers_by_status": {str(k): v for k, v in sorted(statuses.items())},
            "errors_other_than_503": dict(errors), "mismatched_responses": len(mismatched),
            "all_matched": not mismatched and len(latencies) == requests, "rss_mb": rss,
            "rss_growth_100_to_end": (rss["end"] / rss["after_100"] - 1.0
                                      if "after_100" in rss else None)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", type=Path, required=True, help="map directory to serve")
    p.add_argument("--data", type=Path, required=True, help="dataset with the queries")
    p.add_argument("--runs", nargs="+", default=["1:100", "4:200", "16:400"],
                   help="CLIENTS:REQUESTS per run (default 1:100 4:200 16:400)")
    p.add_argument("--max-queue", type=int, default=8)
    p.add_argument("--max-waiting", type=int, default=32)
    p.add_argument("--ray", type=int, nargs="+", default=None, metavar="REPLICAS",
                   help="serve through Ray Serve with these replica counts (e.g. 1 2)")
    p.add_argument("--max-seconds", type=float, default=900.0, help="bound per run")
    p.add_argument("--max-retry-wait", type=float, default=5.0)
    p.add_argument("--iterations", type=int, default=None,
                   help="dense iterations of the served localizer (default: stdloc's, 4)")
    p.add_argument("--json", type=Path, default=Path("outputs/serve_load.json"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    frames = load_dataset(args.data).split("test")
    config = LocalizerConfig()
    if args.iterations is not None:
        config = LocalizerConfig(dense=DenseConfig(iterations=args.iterations))
    localizer = Localizer.from_map(args.map, config)
    route = f"/v1/maps/{args.map.resolve().name}/localize"
    queries = []
    for f in frames:
        res = localizer.localize(f.image_path, f.camera)
        c = f.camera
        queries.append({"filename": Path(f.image_path).name, "route": route,
                        "bytes": Path(f.image_path).read_bytes(),
                        "intrinsics": json.dumps({"fx": c.fx, "fy": c.fy, "cx": c.cx,
                                                  "cy": c.cy}),
                        "expected": res.w2c if res.success else None})
    del localizer
    log = args.json.with_suffix(".server.log")
    log.parent.mkdir(parents=True, exist_ok=True)
    extra = ["--max-queue", str(args.max_queue), "--max-waiting", str(args.max_waiting)]
    if args.iterations is not None:
        extra += ["--iterations", str(args.iterations)]
    servers = ([("single process", [])] if args.ray is None else
               [(f"ray serve, {n} replica(s)", ["--ray", "--replicas", str(n),
                                                "--cpus-per-replica", "1"]) for n in args.ray])
    records = []
    for label, server_args in servers:
        proc, url = launch_local([str(args.map)], extra + server_args, log=log,
                                 env=dict(os.environ, STDLOC_API_KEY=KEY), timeout_s=600)
        try:
            for spec in args.runs:
                clients, requests = (int(v) for v in spec.split(":"))
                rec = run_load(url, proc.pid, queries, clients, requests, args.max_seconds,
                               args.max_retry_wait)
                rec["server"] = label
                records.append(rec)
                growth = rec["rss_growth_100_to_end"]
                print(f"{label}: {clients:3d} clients x {requests:4d}: "
                      f"{rec['throughput_rps']:.2f} req/s, p50 {rec['p50_ms']:.0f} / p95 "
                      f"{rec['p95_ms']:.0f} / p99 {rec['p99_ms']:.0f} ms, answers "
                      f"{rec['answers_by_status']}, errors "
                      f"{rec['errors_other_than_503'] or 'none'}, mismatched "
                      f"{rec['mismatched_responses']}, RSS {rec['rss_mb']['before']:.0f} -> "
                      f"{rec['rss_mb']['end']:.0f} MB"
                      + (f" ({100 * growth:+.1f} % from request 100)" if growth is not None
                         else ""), flush=True)
        finally:
            stop(proc, timeout_s=90)
    write_json(args.json, {"map": str(args.map), "num_queries": len(queries),
                           "dense_iterations": config.dense.iterations if config.dense else 0,
                           "max_queue": args.max_queue, "max_waiting": args.max_waiting,
                           "runs": records})
    print(f"wrote {args.json}")
    return 0 if all(r["all_matched"] and not r["errors_other_than_503"] for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
