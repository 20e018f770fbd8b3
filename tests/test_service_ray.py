"""``stdloc serve --ray``: the same service as a Ray Serve application on a local Ray
instance, answering the same bad-input table as the single-process server."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("ray.serve", reason="stdloc serve --ray needs the stdloc[ray-serve] extra")

from conftest import running_server  # noqa: E402
from stdloc.client import Client  # noqa: E402
from test_service import API_KEY, MAX_BODY_MB, check_bad_input_table  # noqa: E402


@pytest.fixture(scope="module")
def ray_server(small_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``stdloc serve --ray`` on the demo map, one replica; yields its URL once ready."""
    with running_server(small_map, tmp_path_factory, API_KEY,
                        ["--ray", "--replicas", "1", "--max-body-mb", str(MAX_BODY_MB),
                         "--timeout", "120"], timeout_s=400, stop_timeout_s=90,
                        clean_log=False) as (url, _):
        yield url


def test_ray_serve_answers_the_same_bad_input_table(ray_server: str, query, localizer) -> None:
    check_bad_input_table(ray_server, query, localizer)


def test_ray_serve_lists_its_map_and_is_ready(ray_server: str, localizer, queries) -> None:
    """Ready means a replica reported its warm-up (its seconds are in the metrics), and the
    replica's pose is the in-process localizer's (the replica runs one torch thread, so the
    bound allows the rounding of another thread count)."""
    import httpx

    from stdloc.geometry import pose_errors

    with Client(ray_server, api_key=API_KEY) as client:
        assert client.ready()
        (info,) = client.maps()
        assert info["name"] == "room" and info["tracking"] and info["num_gaussians"] > 1000
        frame = queries[1]
        result = client.localize(frame.image_path, frame.camera)
    assert result.success, result.reason
    local = localizer.localize(frame.image_path, frame.camera)
    rot, trans = pose_errors(result.w2c, local.w2c)
    assert trans < 1e-4 and rot < 0.01, (trans, rot)
    metrics = httpx.get(f"{ray_server}/metrics", headers={"X-API-Key": API_KEY}).text
    warm = [line for line in metrics.splitlines()
            if line.startswith('stdloc_warm_up_seconds{map="room"}')]
    assert warm and float(warm[0].split()[-1]) > 0.0, warm


def test_ray_serve_timeout_cancels_the_replica_call(ray_server: str, queries) -> None:
    """A 504 through Ray Serve cancels the replica's call; the next request is served."""
    import httpx

    frame = queries[0]
    c = frame.camera
    form = {"data": {"intrinsics": f'{{"fx": {c.fx}, "fy": {c.fy}, "cx": {c.cx}, '
                                   f'"cy": {c.cy}}}'},
            "files": {"image": ("q.png", Path(frame.image_path).read_bytes(), "image/png")}}
    headers = {"X-API-Key": API_KEY}
    with httpx.Client(base_url=ray_server, timeout=120) as http:
        r = http.post("/v1/maps/room/localize", headers={**headers, "X-Request-Timeout": "0.05"},
                      **form)
        assert r.status_code == 504 and r.json()["error"]["code"] == "timeout", r.text
        r = http.post("/v1/maps/room/localize", headers=headers, **form)
        assert r.status_code == 200 and r.json()["success"], r.text
        metrics = http.get("/metrics", headers=headers).text
    assert "stdloc_timeouts_total 1.0" in metrics
