"""The service under load, against the real server: admission before work, timeouts that free
capacity, first-come-first-served waiting, warm start, and the client's retries.

One server with a single admission slot and three waiting places (``--max-queue 1
--max-waiting 3``) serves these tests; a raw socket that sends a request's headers and only
part of its body holds the slot (admitted, its body still streaming) for as long as a test
needs it.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("fastapi", reason="the service needs the stdloc[serve] extra")
httpx = pytest.importorskip("httpx", reason="the service tests need httpx")

from prometheus_client.parser import text_string_to_metric_families  # noqa: E402
from prometheus_client.samples import Sample  # noqa: E402

from conftest import running_server  # noqa: E402
from stdloc.client import Client, ServiceError, parse_retry_after  # noqa: E402

API_KEY = "admission-test-key-42"
AUTH = {"X-API-Key": API_KEY}
ROUTE = "/v1/maps/room/localize"


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for process {pid}")


def _samples(url: str, name: str) -> list[Sample]:
    """The samples called ``name`` of the server's /metrics (prometheus_client's parser)."""
    text = httpx.get(url + "/metrics", headers=AUTH, timeout=10).text
    return [s for family in text_string_to_metric_families(text) for s in family.samples
            if s.name == name]


def _metric(url: str, name: str, **labels: str) -> float:
    """The sample ``name`` with exactly ``labels`` of the server's /metrics (0 when absent)."""
    return next((s.value for s in _samples(url, name) if s.labels == labels), 0.0)


@pytest.fixture(scope="module")
def tight_server(small_map: Path, tmp_path_factory: pytest.TempPathFactory
                 ) -> Iterator[tuple[str, int]]:
    """``stdloc serve`` with one admission slot and three waiting places; (url, pid)."""
    with running_server(small_map, tmp_path_factory, API_KEY,
                        ["--max-queue", "1", "--max-waiting", "3", "--max-body-mb", "32",
                         "--timeout", "60"]) as (url, proc):
        yield url, proc.pid


def _partial_request(url: str) -> socket.socket:
    """A request whose headers arrive but whose body never finishes."""
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)))
    head = (f"POST {ROUTE} HTTP/1.1\r\nHost: {host}\r\nX-API-Key: {API_KEY}\r\n"
            "Content-Type: multipart/form-data; boundary=hold\r\nContent-Length: 1000000\r\n"
            "\r\n--hold\r\n")
    sock.sendall(head.encode())
    return sock


def _wait_for(url: str, metric: str, value: float) -> None:
    deadline = time.monotonic() + 10
    while _metric(url, metric) < value:
        assert time.monotonic() < deadline, f"{metric} never reached {value}"
        time.sleep(0.02)


@contextlib.contextmanager
def _held_slot(url: str, waiting: int = 0) -> Iterator[None]:
    """Hold the server's admission slot (a request whose body never finishes arriving), and
    ``waiting`` of its waiting places (more such requests, not yet admitted)."""
    socks = [_partial_request(url)]
    try:
        _wait_for(url, "stdloc_queue_depth", 1)
        for i in range(waiting):
            socks.append(_partial_request(url))
            _wait_for(url, "stdloc_admission_waiting", i + 1)
        yield
    finally:
        for sock in socks:
            sock.close()


def _form(frame) -> dict:
    c = frame.camera
    return {"data": {"intrinsics": json.dumps({"fx": c.fx, "fy": c.fy, "cx": c.cx,
                                                "cy": c.cy})},
            "files": {"image": ("q.png", Path(frame.image_path).read_bytes(), "image/png")}}


def _timed_post(url: str, frame, headers: dict | None = None) -> tuple[httpx.Response, float]:
    t0 = time.perf_counter()
    r = httpx.post(url + ROUTE, headers={**AUTH, **(headers or {})}, timeout=120,
                   **_form(frame))
    return r, time.perf_counter() - t0


def test_a_flood_of_large_uploads_is_refused_before_its_bodies_are_read(tight_server,
                                                                        queries) -> None:
    """16 clients upload 24 MB each while the slot is held: all get 503 with Retry-After
    (three after waiting their 2 s deadline, the rest at once), the server's memory does not
    grow by their uploads, and /healthz answers throughout."""
    url, pid = tight_server
    big = os.urandom(24 * 2**20)
    answers: list[tuple[int, str, str, float]] = []
    health: list[tuple[int, float]] = []
    lock = threading.Lock()
    with _held_slot(url):
        rss_before = _rss_mb(pid)
        peak = [rss_before]
        done = threading.Event()

        def watch() -> None:
            with httpx.Client(base_url=url, timeout=10) as http:
                while not done.is_set():
                    t0 = time.perf_counter()
                    status = http.get("/healthz").status_code
                    with lock:
                        health.append((status, time.perf_counter() - t0))
                        peak[0] = max(peak[0], _rss_mb(pid))
                    time.sleep(0.05)

        def upload() -> None:
            t0 = time.perf_counter()
            r = httpx.post(url + ROUTE, headers={**AUTH, "X-Request-Timeout": "2"},
                           data={"intrinsics": "{}"}, files={"image": ("big.png", big)},
                           timeout=60)
            code = r.json()["error"]["code"] if r.status_code >= 400 else ""
            with lock:
                answers.append((r.status_code, r.headers.get("retry-after", ""), code,
                                time.perf_counter() - t0))

        watcher = threading.Thread(target=watch)
        watcher.start()
        clients = [threading.Thread(target=upload) for _ in range(16)]
        for t in clients:
            t.start()
        for t in clients:
            t.join(timeout=120)
        done.set()
        watcher.join(timeout=30)
    assert len(answers) == 16
    assert all((status, code) == (503, "overloaded") and retry.isdigit()
               for status, retry, code, _ in answers), answers
    assert max(seconds for *_, seconds in answers) < 20, answers
    # the uploads were never read: 16 x 24 MB would be 384 MB (measured growth: < 1 MB)
    assert peak[0] - rss_before < 64, (rss_before, peak[0])
    assert len(health) >= 5 and all(status == 200 for status, _ in health)
    assert max(seconds for _, seconds in health) < 3.0, health
    r, _ = _timed_post(url, queries[0])  # and the slot, released, serves again
    assert r.status_code == 200 and r.json()["success"], r.text


def _cancelled(url: str) -> dict[str, float]:
    """``stdloc_cancelled_total`` by stage, from the server's /metrics."""
    return {s.labels["stage"]: s.value for s in _samples(url, "stdloc_cancelled_total")}


def test_a_timed_out_localization_frees_its_slot_at_the_next_stage(tight_server,
                                                                   queries) -> None:
    """With one slot, a request that times out (504) is cancelled at its next stage
    boundary: its localization stops there (counted by the stage it did not start) rather
    than running to its end, and the next request is served."""
    url, _ = tight_server
    full = [_timed_post(url, queries[1])[1] for _ in range(3)]
    timeouts_before = _metric(url, "stdloc_timeouts_total")
    cancelled_before = sum(_cancelled(url).values())
    for _ in range(3):
        r, seconds = _timed_post(url, queries[0], {"X-Request-Timeout": "0.05"})
        assert r.status_code == 504 and r.json()["error"]["code"] == "timeout", r.text
        assert seconds < max(full)
        after, _ = _timed_post(url, queries[1])  # runs once the cancelled one has stopped
        assert after.status_code == 200 and after.json()["success"], after.text
    cancelled = _cancelled(url)
    assert sum(cancelled.values()) == cancelled_before + 3, cancelled
    # before the stage the deadline passed in: features, the sparse stage, the photo
    # refinement, the dense stage or verification (which of them follows the machine's speed)
    assert set(cancelled) <= {"the sparse stage", "the photo refinement", "the dense stage",
                              "verification"}, cancelled
    assert _metric(url, "stdloc_timeouts_total") == timeouts_before + 3
    assert _metric(url, "stdloc_queue_depth") == 0


def test_waiting_requests_are_served_first_come_first_served(tight_server, queries) -> None:
    """Three requests wait for the held slot and are served in arrival order; a fourth,
    beyond the waiting places, is refused at once."""
    url, _ = tight_server
    finished: list[int] = []
    statuses: dict[int, int] = {}
    lock = threading.Lock()

    def send(i: int) -> None:
        r, _ = _timed_post(url, queries[i])
        with lock:
            finished.append(i)
            statuses[i] = r.status_code

    with _held_slot(url):
        threads = []
        for i in range(3):
            threads.append(threading.Thread(target=send, args=(i,)))
            threads[-1].start()
            deadline = time.monotonic() + 10
            while _metric(url, "stdloc_admission_waiting") < i + 1:
                assert time.monotonic() < deadline, f"request {i} is not waiting"
                time.sleep(0.02)
        refused, seconds = _timed_post(url, queries[3])
        assert refused.status_code == 503 and refused.headers["retry-after"].isdigit()
        assert seconds < 2.0
    for t in threads:
        t.join(timeout=60)
    assert finished == [0, 1, 2] and set(statuses.values()) == {200}, (finished, statuses)


def test_client_retries_a_503_after_retry_after(tight_server, queries) -> None:
    """The client retries 503 answers, waiting their Retry-After (capped), a bounded number of
    times; it succeeds once the slot frees, and raises the 503 when its tries run out."""
    url, _ = tight_server
    frame = queries[0]
    with Client(url, api_key=API_KEY, attempts=3, max_retry_wait=0.3) as client:
        with _held_slot(url, waiting=3):  # every try is refused at once
            refused = _metric(url, "stdloc_refused_total")
            t0 = time.perf_counter()
            with pytest.raises(ServiceError) as err:
                client.localize(frame.image_path, frame.camera)
            elapsed = time.perf_counter() - t0
            assert _metric(url, "stdloc_refused_total") == refused + 3  # 3 tries, no more
        assert err.value.status == 503 and err.value.retry_after >= 1
        assert 2 * 0.3 - 0.05 < elapsed < 10, elapsed  # two waits of the capped Retry-After
    with Client(url, api_key=API_KEY, attempts=20, max_retry_wait=0.3) as client:
        result: list = []
        with _held_slot(url, waiting=3):
            worker = threading.Thread(target=lambda: result.append(
                client.localize(frame.image_path, frame.camera)))
            worker.start()
            time.sleep(1.0)  # a few refusals, then the slot frees
        worker.join(timeout=60)
        assert result and result[0].success, result


def test_retry_after_in_both_forms() -> None:
    now = 1_800_000_000.0
    assert parse_retry_after("7") == 7.0
    date = time.strftime("%a, %d %b %Y %H:%M:%S GMT", time.gmtime(now + 3))
    assert parse_retry_after(date, now=now) == pytest.approx(3.0)
    assert parse_retry_after(time.strftime("%a, %d %b %Y %H:%M:%S GMT", time.gmtime(now - 60)),
                             now=now) == 0.0
    assert parse_retry_after("soon") is None and parse_retry_after(None) is None
    client = Client("http://127.0.0.1:9", max_retry_wait=2.0)
    assert client._retry_wait(ServiceError(503, "overloaded", "", 30.0)) == 2.0  # capped
    assert client._retry_wait(ServiceError(503, "overloaded", "", None)) is True  # backoff
    assert client._retry_wait(ServiceError(504, "timeout", "", 1.0)) is False  # not retried
    assert client._retry_wait(ServiceError(422, "invalid_image", "")) is False
    client.close()


def test_client_quotes_map_names_and_caches_the_map_list(tight_server, queries) -> None:
    url, _ = tight_server
    listed = {"endpoint": "/v1/maps", "status": "200"}  # stdloc_requests_total's labels
    before = _metric(url, "stdloc_requests_total", **listed)
    frame = queries[0]
    with Client(url, api_key=API_KEY) as client:
        assert [m["name"] for m in client.maps()] == ["room"]
        assert client.localize(frame.image_path, frame.camera).success  # uses the cache
        assert client.maps()[0]["tracking"] is True
        assert _metric(url, "stdloc_requests_total", **listed) == before + 1
        client.maps(refresh=True)
        assert _metric(url, "stdloc_requests_total", **listed) == before + 2
        for name in ("no such map", "a?b", "ü/x"):
            with pytest.raises(ServiceError) as err:
                client.localize(frame.image_path, frame.camera, map_name=name)
            # quoted, the name reaches the map lookup ("a?b" unquoted would be a query)
            if "/" not in name:
                assert err.value.code == "unknown_map" and repr(name) in err.value.message
            else:  # a map name never holds a slash: no route matches
                assert err.value.status == 404


def test_readyz_waits_for_the_warm_up(small_map: Path) -> None:
    """/readyz is 503 ("warming", with Retry-After) until the map's warm-up localization has
    run, then 200; /healthz (liveness) answers at once; both need no key. A map whose warm-up
    fails keeps /readyz at 503 and names it."""
    from fastapi.testclient import TestClient

    from stdloc.localize import Localizer
    from stdloc.service.app import ServiceConfig, create_app
    from stdloc.service.engines import LocalEngine

    class BrokenWarmUp(LocalEngine):
        def warm_up(self) -> float:
            raise RuntimeError("no kernels here")

    loc = Localizer.from_map(small_map)
    app = create_app({"room": loc}, ServiceConfig(api_key=API_KEY), warm_up=True)
    with TestClient(app) as http:
        first = http.get("/readyz")
        assert first.status_code == 503, first.text
        assert first.json() == {"status": "warming", "maps": {"room": "warming"}}
        assert first.headers["retry-after"].isdigit()
        assert http.get("/healthz").status_code == 200
        deadline = time.monotonic() + 120
        while (r := http.get("/readyz")).status_code != 200:
            assert time.monotonic() < deadline, r.text
            time.sleep(0.1)
        assert r.json() == {"status": "ready", "maps": {"room": "ready"}}
        metrics = http.get("/metrics", headers=AUTH).text
        warm = [line for line in metrics.splitlines()
                if line.startswith('stdloc_warm_up_seconds{map="room"}')]
        assert warm and float(warm[0].split()[-1]) > 0
    broken = create_app({"room": BrokenWarmUp(loc)}, ServiceConfig(api_key=API_KEY),
                        warm_up=True)
    with TestClient(broken) as http:
        deadline = time.monotonic() + 30
        while (r := http.get("/readyz")).json()["status"] == "warming":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert r.status_code == 503 and r.json() == {"status": "failed",
                                                     "maps": {"room": "failed"}}


@pytest.mark.parametrize("args, words", [
    (["--api-key-file", "/nonexistent/key"], "API key file not found"),
    ([], "no API key"),
])
def test_a_bad_api_key_fails_before_the_maps_load(small_map: Path, tmp_path: Path,
                                                  args: list[str], words: str) -> None:
    env = {k: v for k, v in os.environ.items() if k != "STDLOC_API_KEY"}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "stdloc.cli", "serve", f"room={small_map}",
                          "--host", "127.0.0.1", "--port", "9", *args], env=env,
                         capture_output=True, text=True, timeout=120)
    seconds = time.perf_counter() - t0
    assert out.returncode != 0 and words in out.stderr, out.stderr
    assert "loaded from" not in out.stderr  # the map was never loaded
    assert seconds < 60, seconds  # the interpreter and imports only
