"""The localization service: input validation, and the real server (uvicorn in a subprocess
on a free loopback port) answering good and bad requests."""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("fastapi", reason="the service needs the stdloc[serve] extra")
httpx = pytest.importorskip("httpx", reason="the service tests need httpx")

from conftest import running_server  # noqa: E402
from stdloc.cameras import Camera  # noqa: E402
from stdloc.client import Client, ServiceError  # noqa: E402
from stdloc.service.inputs import InputError, decode_image, parse_camera, parse_prior  # noqa: E402
from stdloc.service.serve import (  # noqa: E402
    is_loopback,
    parse_map_spec,
    read_api_key,
)

API_KEY = "test-key-0123456789"
MAX_BODY_MB = 2


def _png(arr: np.ndarray, **kwargs) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr, **kwargs).save(buf, format="PNG")
    return buf.getvalue()


def _jpeg(arr: np.ndarray, exif: bytes | None = None) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=95, **({"exif": exif} if exif else {}))
    return buf.getvalue()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    body = kind + data
    return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)


def _png_header(width: int, height: int) -> bytes:
    """A small PNG whose header claims ``width`` x ``height`` (a decompression bomb's)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
            + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 1024)) + _png_chunk(b"IEND", b""))


def _exif_rotated(arr: np.ndarray) -> bytes:
    """``arr`` rotated 90 deg in storage, with EXIF orientation 6 so it displays as ``arr``."""
    stored = np.ascontiguousarray(np.rot90(arr, k=1))  # viewers rotate 270 (=-90) back
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 CW to display
    return _jpeg(stored, exif.tobytes())


# -- input validation, no server -------------------------------------------------------------

def test_decode_image_modes_and_exif() -> None:
    rgb = (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8)
    assert np.allclose(decode_image(_png(rgb), max_pixels=10**6), rgb / 255.0)
    gray = decode_image(_png(rgb[..., 0]), max_pixels=10**6)
    assert gray.shape == (40, 60, 3) and np.allclose(gray[..., 1], rgb[..., 0] / 255.0)
    rgba = np.concatenate([rgb, np.full((40, 60, 1), 7, np.uint8)], axis=2)
    assert np.allclose(decode_image(_png(rgba), max_pixels=10**6), rgb / 255.0)
    sixteen = (rgb[..., 0].astype(np.uint16) * 257)
    out16 = decode_image(_png(sixteen), max_pixels=10**6)
    assert np.allclose(out16[..., 0], rgb[..., 0] / 255.0, atol=1e-6)
    yy, xx = np.mgrid[0:40, 0:60]
    smooth = np.stack([xx * 4, yy * 6, 255 - xx * 4], -1).astype(np.uint8)
    shown = decode_image(_exif_rotated(smooth), max_pixels=10**6)
    assert shown.shape == (40, 60, 3)  # the displayed orientation, not the stored one
    assert np.abs(shown - smooth / 255.0).mean() < 0.02


@pytest.mark.parametrize("data, status, code", [
    (b"", 400, "invalid_image"),
    (b"not an image at all", 400, "invalid_image"),
    (_png_header(50000, 50000), 413, "image_too_large"),
    (_png(np.zeros((1, 1, 3), np.uint8)), 422, "image_too_small"),
])
def test_decode_image_errors(data: bytes, status: int, code: str) -> None:
    with pytest.raises(InputError) as err:
        decode_image(data, max_pixels=40_000_000)
    assert (err.value.status, err.value.code) == (status, code)


def test_parse_camera_rules() -> None:
    cam = parse_camera(64, 48, json.dumps({"fx": 50, "fy": 50, "cx": 32, "cy": 24}))
    assert (cam.width, cam.height, cam.fx) == (64, 48, 50.0)
    line = parse_camera(64, 48, camera="1 SIMPLE_PINHOLE 64 48 50 32 24")
    assert np.allclose(line.K, cam.K)
    bad = {
        "nan": ('{"fx": NaN, "fy": 50, "cx": 32, "cy": 24}', "finite"),
        "neg": ('{"fx": -5, "fy": 50, "cx": 32, "cy": 24}', "positive"),
        "pp": ('{"fx": 50, "fy": 50, "cx": 300, "cy": 24}', "outside"),
        "ratio": ('{"fx": 500, "fy": 50, "cx": 32, "cy": 24}', "implausible"),
        "type": ('{"fx": "50", "fy": 50, "cx": 32, "cy": 24}', "must be a number"),
        "missing": ('{"fx": 50, "fy": 50, "cx": 32}', "misses 'cy'"),
    }
    for name, (text, words) in bad.items():
        with pytest.raises(InputError, match=words) as err:
            parse_camera(64, 48, text)
        assert err.value.code == "invalid_intrinsics", name
    with pytest.raises(InputError) as err:
        parse_camera(64, 48, camera="1 PINHOLE 640 480 500 500 320 240")
    assert err.value.code == "camera_size_mismatch"
    with pytest.raises(InputError, match="not supported"):
        parse_camera(64, 48, camera="1 OPENCV 64 48 50 50 32 24 0 0 0 0")


def test_parse_prior_and_api_key_rules(tmp_path: Path) -> None:
    w2c = np.eye(4)
    w2c[:3, 3] = [1, 2, 3]
    assert np.allclose(parse_prior(json.dumps(w2c.tolist())), w2c)
    q = parse_prior(json.dumps({"quaternion_wxyz": [1, 0, 0, 0], "translation": [1, 2, 3]}))
    assert np.allclose(q, w2c)
    with pytest.raises(InputError, match="rigid"):
        parse_prior(json.dumps((2 * np.eye(4)).tolist()))
    assert parse_map_spec("office=/maps/a") == ("office", Path("/maps/a"))
    assert parse_map_spec("/maps/kitchen/") == ("kitchen", Path("/maps/kitchen/"))
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")
    with pytest.raises(ValueError, match="loopback"):
        read_api_key(None, True, "0.0.0.0")
    assert read_api_key(None, True, "127.0.0.1") is None
    with pytest.raises(ValueError, match="no API key"):
        read_api_key(None, False, "127.0.0.1", environ={})
    assert read_api_key(None, False, "::1", environ={"STDLOC_API_KEY": " k "}) == "k"
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        read_api_key(tmp_path / "empty", False, "127.0.0.1")


# -- the real server -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def server(small_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``stdloc serve`` on the demo map in a subprocess; yields its base URL."""
    with running_server(small_map, tmp_path_factory, API_KEY,
                        ["--max-body-mb", str(MAX_BODY_MB), "--timeout", "120"]) as (url, _):
        yield url


def _intr(cam: Camera, **over) -> str:
    d = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
    d.update(over)
    return json.dumps(d)


def test_results_equal_the_in_process_localizer(server: str, localizer, queries) -> None:
    with Client(server, api_key=API_KEY) as client:
        assert client.health()["status"] == "ok"
        assert [m["name"] for m in client.maps()] == ["room"]
        for frame in queries[:3]:
            remote = client.localize(frame.image_path, frame.camera)
            local = localizer.localize(frame.image_path, frame.camera)
            # the demo room's first queries localize (dense 0.4-1.7 cm, every rounding
            # variant of benchmarks/rounding_spread.py): a service that fails them all fails
            assert local.success and remote.success, (remote.reason, local.reason)
            np.testing.assert_allclose(remote.w2c, local.w2c, atol=1e-6)
            assert remote.raw["num_inliers"] == local.num_inliers


def _cases(query: tuple[np.ndarray, Camera, Path]) -> dict[str, tuple[Callable, int, str]]:
    """name -> (request function(client, url), expected status, expected error code or "")."""
    rgb, cam, path = query
    good = path.read_bytes()
    auth = {"Authorization": f"Bearer {API_KEY}"}
    loc = "/v1/maps/room/localize"

    def post(files=None, data=None, headers=auth, route=loc, **kw):
        return lambda c: c.post(route, files=files, data=data, headers=headers, **kw)

    def img(data: bytes, name: str = "q.png", mime: str = "image/png"):
        return {"image": (name, data, mime)}

    h, w = rgb.shape[:2]
    rgba = np.concatenate([rgb, np.full((h, w, 1), 255, np.uint8)], axis=2)
    gif = io.BytesIO()
    Image.fromarray(rgb).save(gif, format="GIF")
    return {
        "corrupt jpeg": (post(img(_jpeg(rgb)[:200] + b"\x00" * 500, "q.jpg", "image/jpeg"),
                              {"intrinsics": _intr(cam)}), 400, "invalid_image"),
        "truncated png": (post(img(good[: len(good) // 2]), {"intrinsics": _intr(cam)}), 400,
                          "invalid_image"),
        "16-bit png": (post(img(_png(rgb[..., 1].astype(np.uint16) * 257)),
                            {"intrinsics": _intr(cam)}), 200, ""),
        "rgba png": (post(img(_png(rgba)), {"intrinsics": _intr(cam)}), 200, ""),
        "grayscale png": (post(img(_png(rgb[..., 1])), {"intrinsics": _intr(cam)}), 200, ""),
        "1x1 png": (post(img(_png(np.zeros((1, 1, 3), np.uint8))),
                         {"intrinsics": _intr(cam, cx=0.5, cy=0.5)}), 422, "image_too_small"),
        "png claiming 50000x50000": (post(img(_png_header(50000, 50000)),
                                          {"intrinsics": _intr(cam)}), 413, "image_too_large"),
        "exif-rotated photo": (post(img(_exif_rotated(rgb), "q.jpg", "image/jpeg"),
                                    {"intrinsics": _intr(cam)}), 200, ""),
        "exif-rotated, stored-frame size": (
            post(img(_exif_rotated(rgb), "q.jpg", "image/jpeg"),
                 {"intrinsics": _intr(cam, width=h, height=w, cx=h / 2, cy=w / 2)}), 422,
            "camera_size_mismatch"),
        "wrong camera size": (post(img(good), {"camera": f"1 PINHOLE {2 * w} {2 * h} "
                                               f"{cam.fx} {cam.fy} {cam.cx} {cam.cy}"}), 422,
                              "camera_size_mismatch"),
        "nan focal": (post(img(good), {"intrinsics": _intr(cam).replace(
            f'"fx": {cam.fx}', '"fx": NaN')}), 422, "invalid_intrinsics"),
        "negative focal": (post(img(good), {"intrinsics": _intr(cam, fy=-cam.fy)}), 422,
                           "invalid_intrinsics"),
        "principal point outside": (post(img(good), {"intrinsics": _intr(cam, cx=5 * w)}), 422,
                                    "invalid_intrinsics"),
        "implausible fx/fy": (post(img(good), {"intrinsics": _intr(cam, fx=10 * cam.fy)}), 422,
                              "invalid_intrinsics"),
        "missing image": (post(None, {"intrinsics": _intr(cam)}), 422, "missing_field"),
        "missing intrinsics": (post(img(good), {"other": "1"}), 422, "unknown_field"),
        "no camera at all": (post(img(good), None), 422, "missing_field"),
        "wrong type": (post(img(good), {"intrinsics": _intr(cam, fx="wide")}), 422,
                       "invalid_intrinsics"),
        "intrinsics not json": (post(img(good), {"intrinsics": "fx=1"}), 422, "invalid_json"),
        "image sent as text": (post(None, {"image": "abc", "intrinsics": _intr(cam)}), 422,
                               "invalid_field"),
        "distorted camera model": (post(img(good), {"camera": f"1 OPENCV {w} {h} 1 1 1 1 0 0 0 "
                                                    "0"}), 422, "invalid_intrinsics"),
        "bad prior": (post(img(good), {"intrinsics": _intr(cam), "prior_w2c": "[[1, 2]]"}), 422,
                      "invalid_prior"),
        "prior not json": (post(img(good), {"intrinsics": _intr(cam), "prior_w2c": "eye(4)"}),
                           422, "invalid_json"),
        "prior quaternion of 3": (post(img(good), {"intrinsics": _intr(cam), "prior_w2c":
                                                   json.dumps({"quaternion_wxyz": [1, 0, 0],
                                                               "translation": [0, 0, 0]})}),
                                  422, "invalid_prior"),
        "intrinsics as a list": (post(img(good), {"intrinsics": "[1, 2, 3, 4]"}), 422,
                                 "invalid_intrinsics"),
        "intrinsics width mismatch": (post(img(good), {"intrinsics": _intr(cam, width=w + 1)}),
                                      422, "camera_size_mismatch"),
        "intrinsics and camera": (post(img(good), {"intrinsics": _intr(cam), "camera":
                                                   f"1 PINHOLE {w} {h} 1 1 1 1"}), 422,
                                  "ambiguous_camera"),
        "timeout header not a number": (post(img(good), {"intrinsics": _intr(cam)},
                                             headers={**auth, "X-Request-Timeout": "soon"}),
                                        422, "invalid_header"),
        "timeout header negative": (post(img(good), {"intrinsics": _intr(cam)},
                                         headers={**auth, "X-Request-Timeout": "-1"}), 422,
                                    "invalid_header"),
        "timeout header infinite": (post(img(good), {"intrinsics": _intr(cam)},
                                         headers={**auth, "X-Request-Timeout": "inf"}), 422,
                                    "invalid_header"),
        "unknown map": (post(img(good), {"intrinsics": _intr(cam)},
                             route="/v1/maps/kitchen/localize"), 404, "unknown_map"),
        "missing api key": (post(img(good), {"intrinsics": _intr(cam)}, headers={}), 401,
                            "unauthorized"),
        "wrong api key": (post(img(good), {"intrinsics": _intr(cam)},
                               headers={"X-API-Key": API_KEY + "x"}), 401, "unauthorized"),
        "oversized body": (post(img(b"\x89PNG" + os.urandom(MAX_BODY_MB * 2**20 + 10)),
                                {"intrinsics": _intr(cam)}), 413, "payload_too_large"),
        "non-image bytes": (post(img(b"%PDF-1.4 not a picture", "q.pdf", "application/pdf"),
                                 {"intrinsics": _intr(cam)}), 400, "invalid_image"),
        "gif image": (post(img(gif.getvalue(), "q.gif", "image/gif"),
                           {"intrinsics": _intr(cam)}), 415, "unsupported_image_format"),
        "wrong content type": (lambda c: c.post(loc, json={"image": "x"}, headers=auth), 415,
                               "unsupported_media_type"),
        "unknown route": (lambda c: c.get("/v2/whatever", headers=auth), 404, "not_found"),
        "wrong method": (lambda c: c.get(loc, headers=auth), 405, "method_not_allowed"),
    }


def check_bad_input_table(url: str, query, localizer) -> None:
    """Every documented bad input gets its 4xx and code from the server at ``url``, which keeps
    serving; a good request then matches the in-process localizer."""
    rgb, cam, path = query
    cases = _cases(query)
    assert len(cases) >= 20
    failures = []
    with httpx.Client(base_url=url, timeout=120) as http:
        for name, (request, status, code) in cases.items():
            r = request(http)
            body = r.json()
            got_code = body.get("error", {}).get("code", "") if r.status_code >= 400 else ""
            if (r.status_code, got_code) != (status, code):
                failures.append(f"{name}: {r.status_code} {body} (expected {status} {code})")
            if r.status_code == 200:
                assert "success" in body and body["image_size"] == [cam.width, cam.height]
            assert http.get("/healthz").status_code == 200, f"server down after {name!r}"
        assert not failures, "\n".join(failures)
        metrics = http.get("/metrics", headers={"X-API-Key": API_KEY}).text
        assert ('stdloc_requests_total{endpoint="/v1/maps/{name}/localize",status="422"}'
                in metrics)
        assert "stdloc_stage_seconds_bucket" in metrics and "stdloc_queue_depth" in metrics
        assert 'status="500"' not in metrics
    with Client(url, api_key=API_KEY) as client:  # and the next good request still works
        remote = client.localize(path, cam)
        local = localizer.localize(path, cam)
        assert remote.success and local.success, (remote.reason, local.reason)
        np.testing.assert_allclose(remote.w2c, local.w2c, atol=1e-6)
        with pytest.raises(ServiceError) as err:
            client.localize(path, cam, map_name="nope")
        assert err.value.status == 404 and err.value.code == "unknown_map"


def test_bad_input_table(server: str, query, localizer) -> None:
    check_bad_input_table(server, query, localizer)


def test_tracking_mode_through_the_service(server: str, localizer, queries) -> None:
    """The server's tracking answer is the in-process localizer's, refined by the photos
    (the dense stage is not needed when they succeed)."""
    from stdloc.geometry import perturb_pose, pose_errors

    frame = queries[1]
    prior = perturb_pose(frame.camera.w2c, 0.05, 3.0, np.random.default_rng(3))
    with Client(server, api_key=API_KEY) as client:
        res = client.localize(frame.image_path, frame.camera, prior_w2c=prior)
    assert res.raw["mode"] == "tracking" and res.raw["sparse"] is None
    assert res.success, res.reason
    assert res.raw["photo"]["success"] and "dense" not in res.raw, res.raw
    local = localizer.localize(frame.image_path, frame.camera, prior_w2c=prior)
    np.testing.assert_allclose(res.w2c, local.w2c, atol=1e-6)
    rot, trans = pose_errors(res.w2c, frame.camera.w2c)
    # measured 2.0 mm / 0.08 deg from the 5 cm / 3 deg prior
    assert trans < 0.01 and rot < 0.5, (trans, rot)
    assert res.timing_ms["sparse_pnp"] == 0.0 and res.timing_ms["photo_refinement"] > 0


def test_metrics_are_labelled_by_route_and_localizer_input_errors_are_4xx(
        small_map: Path, queries) -> None:
    """1,000 random paths create no new metric series (labels are route templates), and a
    tracking prior for a map served with neither a dense stage nor photos is a 422, not a
    500."""
    from fastapi.testclient import TestClient

    from stdloc.localize import Localizer, LocalizerConfig
    from stdloc.service.app import ServiceConfig, create_app

    loc = Localizer.from_map(small_map, LocalizerConfig(dense=None, photos=None))
    app = create_app({"room": loc}, ServiceConfig(api_key=API_KEY))
    rng = np.random.default_rng(0)
    auth = {"X-API-Key": API_KEY}
    with TestClient(app) as http:
        for i in range(1000):
            path = "/" + "/".join(f"{rng.integers(1 << 30):x}" for _ in range(1 + i % 3))
            assert http.get(path, headers=auth if i % 2 else {}).status_code in (401, 404)
        frame = queries[0]
        fields = {"intrinsics": _intr(frame.camera),
                  "prior_w2c": json.dumps(frame.camera.w2c.tolist())}
        r = http.post("/v1/maps/room/localize", headers=auth, data=fields,
                      files={"image": ("q.png", Path(frame.image_path).read_bytes())})
        assert r.status_code == 422 and r.json()["error"]["code"] == "tracking_unavailable"
        assert "dense stage and without photos" in r.json()["error"]["message"], r.text
        metrics = http.get("/metrics", headers=auth).text
    endpoints = {line.split('endpoint="')[1].split('"')[0] for line in metrics.splitlines()
                 if line.startswith("stdloc_requests_total{")}
    assert endpoints == {"<unmatched>", "/v1/maps/{name}/localize"}, endpoints
    assert 'stdloc_requests_total{endpoint="<unmatched>",status="404"} 500.0' in metrics


class _FailingEngine:
    """A served map whose localizer raises ``error`` (a bug, or an input error it found)."""

    def __init__(self, engine, error: Exception) -> None:
        self._engine, self._error = engine, error

    def info(self):
        return self._engine.info()

    def localize(self, image, camera, prior_w2c, should_stop):
        raise self._error

    def warm_up(self) -> float:
        return 0.0


def test_internal_errors_are_500_and_input_errors_422(localizer, queries,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    """Only the localizer's input errors are the client's; any other exception, a
    ``ValueError`` too, is a logged 500 (before, every ``ValueError`` was a 422)."""
    import logging

    from fastapi.testclient import TestClient

    from stdloc.localize import LocalizationInputError
    from stdloc.service.app import create_app
    from stdloc.service.engines import LocalEngine

    engine = LocalEngine(localizer)
    app = create_app({"bug": _FailingEngine(engine, ValueError("operands could not be "
                                                                "broadcast together")),
                      "input": _FailingEngine(engine, LocalizationInputError("bad query")),
                      "room": engine})
    frame = queries[0]
    form = {"data": {"intrinsics": _intr(frame.camera)},
            "files": {"image": ("q.png", Path(frame.image_path).read_bytes())}}
    with TestClient(app, raise_server_exceptions=False) as http, \
            caplog.at_level(logging.ERROR, logger="stdloc.service.app"):
        r = http.post("/v1/maps/bug/localize", **form)
        assert r.status_code == 500 and r.json()["error"]["code"] == "internal", r.text
        assert "ValueError" in r.json()["error"]["message"]
        assert "operands could not be broadcast" in caplog.text  # logged with its traceback
        r = http.post("/v1/maps/input/localize", **form)
        assert r.status_code == 422 and r.json()["error"] == {"code": "invalid_request",
                                                              "message": "bad query"}
        r = http.post("/v1/maps/room/localize", **form)
        assert r.status_code == 200 and r.json()["success"], r.text


def test_tracking_on_a_map_served_without_the_dense_stage(small_map: Path, queries) -> None:
    """``stdloc serve --no-dense``: the photos refine a prior, so tracking is offered and
    works (before: 422 ``tracking_unavailable``)."""
    from fastapi.testclient import TestClient

    from stdloc.geometry import perturb_pose, pose_errors
    from stdloc.localize import Localizer, LocalizerConfig
    from stdloc.service.app import create_app

    app = create_app({"room": Localizer.from_map(small_map, LocalizerConfig(dense=None))})
    frame = queries[2]
    prior = perturb_pose(frame.camera.w2c, 0.05, 3.0, np.random.default_rng(4))
    with TestClient(app) as http:
        assert http.get("/v1/maps").json()["maps"][0]["tracking"]
        r = http.post("/v1/maps/room/localize",
                      data={"intrinsics": _intr(frame.camera),
                            "prior_w2c": json.dumps(prior.tolist())},
                      files={"image": ("q.png", Path(frame.image_path).read_bytes())})
    out = r.json()
    assert r.status_code == 200 and out["success"] and out["mode"] == "tracking", r.text
    assert out["photo"]["success"] and "dense" not in out
    trans = pose_errors(np.asarray(out["w2c"]), frame.camera.w2c)[1]
    assert trans < 0.01, trans
