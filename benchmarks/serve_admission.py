"""Admission and cancellation of ``stdloc serve``, measured: the numbers behind
``tests/test_service_admission.py``.

Starts ``stdloc serve MAP --max-queue 1 --max-waiting 3`` on a loopback port and measures:

* **flood**: with the only slot held by a request whose body never completes, ``--clients``
  uploads of ``--upload-mb`` each (``X-Request-Timeout: 2``): their answers and latencies, the
  server's RSS before and at its peak, and ``/healthz`` latency throughout;
* **cancel**: ``--rounds`` times, a request with ``X-Request-Timeout: 0.05`` (504) followed at
  once by a normal one: the time from the 504 to that answer, against one localization.

    python benchmarks/serve_admission.py --map stdloc_demo/map --data stdloc_demo/data \\
        --json outputs/serve_admission.json
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from stdloc.data import load_dataset
from stdloc.evaluate import write_json
from stdloc.service.serve import launch_local, stop

KEY = "serve-admission-benchmark-key"


def _rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return next(int(line.split()[1]) / 1024.0 for line in status.splitlines()
                if line.startswith("VmRSS:"))


def _gauge(http: httpx.Client, name: str) -> float:
    text = http.get("/metrics", headers={"X-API-Key": KEY}).text
    return next((float(line.split()[-1]) for line in text.splitlines()
                 if line.startswith(name + " ")), 0.0)


def _hold(url: str, route: str) -> socket.socket:
    """A request that is admitted but whose body never completes."""
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)))
    sock.sendall((f"POST {route} HTTP/1.1\r\nHost: {host}\r\nX-API-Key: {KEY}\r\n"
                  "Content-Type: multipart/form-data; boundary=b\r\nContent-Length: 999999\r\n"
                  "\r\n--b\r\n").encode())
    return sock


def flood(url: str, pid: int, route: str, clients: int, upload_mb: int) -> dict[str, Any]:
    big = os.urandom(upload_mb * 2**20)
    answers: list[tuple[int, float]] = []
    health: list[float] = []
    lock = threading.Lock()
    with httpx.Client(base_url=url, timeout=30) as http:
        holder = _hold(url, route)
        deadline = time.monotonic() + 10
        while _gauge(http, "stdloc_queue_depth") < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        rss = {"before": _rss_mb(pid)}
        peak = [rss["before"]]
        done = threading.Event()

        def probe() -> None:
            while not done.is_set():
                t0 = time.perf_counter()
                ok = http.get("/healthz").status_code == 200
                with lock:
                    health.append(time.perf_counter() - t0 if ok else float("inf"))
                    peak[0] = max(peak[0], _rss_mb(pid))
                time.sleep(0.05)

        def upload() -> None:
            t0 = time.perf_counter()
            r = httpx.post(url + route, headers={"X-API-Key": KEY, "X-Request-Timeout": "2"},
                           data={"intrinsics": "{}"}, files={"image": ("big.png", big)},
                           timeout=60)
            with lock:
                answers.append((r.status_code, time.perf_counter() - t0))

        prober = threading.Thread(target=probe)
        prober.start()
        uploads = [threading.Thread(target=upload) for _ in range(clients)]
        for t in uploads:
            t.start()
        for t in uploads:
            t.join(timeout=120)
        done.set()
        prober.join(timeout=30)
        holder.close()
    rss["peak"] = peak[0]
    seconds = [s for _, s in answers]
    return {"clients": clients, "upload_mb": upload_mb,
            "statuses": sorted({status for status, _ in answers}),
            "answer_s_median": float(np.median(seconds)), "answer_s_max": max(seconds),
            "rss_mb": rss, "rss_growth_mb": rss["peak"] - rss["before"],
            "healthz_probes": len(health), "healthz_ms_max": 1e3 * max(health)}


def cancel(url: str, route: str, form: dict[str, Any], rounds: int) -> dict[str, Any]:
    def post(headers: dict[str, str]) -> tuple[int, float]:
        t0 = time.perf_counter()
        r = http.post(route, headers={"X-API-Key": KEY, **headers}, **form)
        return r.status_code, time.perf_counter() - t0

    with httpx.Client(base_url=url, timeout=120) as http:
        full = [post({})[1] for _ in range(rounds)]
        gaps = []
        for _ in range(rounds):
            status, _ = post({"X-Request-Timeout": "0.05"})
            assert status == 504, status
            status, gap = post({})
            assert status == 200, status
            gaps.append(gap)
    return {"localization_s_median": float(np.median(full)),
            "after_504_s": gaps, "after_504_s_median": float(np.median(gaps)),
            "ratio_to_one_localization": float(np.median(gaps) / np.median(full))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True, help="dataset with the queries")
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--upload-mb", type=int, default=24)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--json", type=Path, default=Path("outputs/serve_admission.json"))
    args = p.parse_args(argv)
    frame = load_dataset(args.data).split("test")[0]
    c = frame.camera
    form = {"data": {"intrinsics": json.dumps({"fx": c.fx, "fy": c.fy, "cx": c.cx,
                                                "cy": c.cy})},
            "files": {"image": ("q.png", Path(frame.image_path).read_bytes(), "image/png")}}
    route = f"/v1/maps/{args.map.resolve().name}/localize"
    args.json.parent.mkdir(parents=True, exist_ok=True)
    proc, url = launch_local([str(args.map)], ["--max-queue", "1", "--max-waiting", "3",
                                               "--max-body-mb", str(args.upload_mb + 8)],
                             log=args.json.with_suffix(".server.log"),
                             env=dict(os.environ, STDLOC_API_KEY=KEY))
    try:
        record = {"flood": flood(url, proc.pid, route, args.clients, args.upload_mb),
                  "cancel": cancel(url, route, form, args.rounds)}
    finally:
        stop(proc)
    f, k = record["flood"], record["cancel"]
    print(f"flood: {f['clients']} x {f['upload_mb']} MB uploads with the slot held: answers "
          f"{f['statuses']}, median {f['answer_s_median']:.2f} s, max {f['answer_s_max']:.2f} "
          f"s; server RSS {f['rss_mb']['before']:.0f} -> peak {f['rss_mb']['peak']:.0f} MB; "
          f"/healthz {f['healthz_probes']} probes, max {f['healthz_ms_max']:.0f} ms")
    print(f"cancel: one localization {k['localization_s_median']:.3f} s; from a 504 to the "
          f"next answer {k['after_504_s_median']:.3f} s median "
          f"({k['ratio_to_one_localization']:.2f}x)")
    write_json(args.json, record)
    return 0 if f["statuses"] == [503] else 1


if __name__ == "__main__":
    sys.exit(main())
