"""A client of the localization service (``stdloc serve``), mirroring ``Localizer.localize``.

    from stdloc.client import Client

    with Client("http://127.0.0.1:8000", api_key="...") as client:
        result = client.localize("query.jpg", camera, map_name="office")
        if result.success:
            print(result.w2c)          # [4, 4] world-to-camera

Images are sent as files (a path or bytes as they are; arrays encoded as PNG). Errors the
service answers with (4xx, 503, 504) raise :class:`ServiceError` with its status and code.

A 503 (overloaded, or not ready) is retried after its ``Retry-After`` (seconds or an
HTTP-date, capped at ``max_retry_wait``), at most ``attempts`` tries in all, with ``stamina``;
the service answers 503 only before it has read the request, so a retry never repeats work.
Nothing else is retried. Needs ``httpx`` and ``stamina`` (the ``stdloc[serve]`` extra).
"""

from __future__ import annotations

import datetime as dt
import email.utils
import io
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import numpy as np
import stamina
from PIL import Image

from stdloc.cameras import Camera

__all__ = ["Client", "RemoteResult", "ServiceError", "parse_retry_after"]


class ServiceError(Exception):
    """An error answer of the service: HTTP ``status``, ``code`` and ``message``."""

    def __init__(self, status: int, code: str, message: str,
                 retry_after: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message
        self.retry_after = retry_after


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header: delay-seconds (``"3"``) or an
    HTTP-date (``"Wed, 21 Oct 2026 07:28:00 GMT"``, counted from ``now``, a Unix time;
    a past date is 0). None when absent or unreadable."""
    if value is None or not value.strip():
        return None
    text = value.strip()
    if text.isdigit():
        return float(text)
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.timezone.utc)
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


@dataclass(frozen=True)
class RemoteResult:
    """The service's answer for one query (the fields of ``LocalizationResult.to_dict``).

    Attributes:
        success: a pose was found and verified.
        reason: why not ("" on success).
        w2c: world-to-camera pose, None on failure. # [4, 4] float64
        confidence: in [0, 1].
        timing_ms: per-stage milliseconds measured in the service.
        raw: the whole JSON answer.
    """

    success: bool
    reason: str
    w2c: np.ndarray | None
    confidence: float
    timing_ms: dict[str, float]
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RemoteResult:
        w2c = None if data.get("w2c") is None else np.asarray(data["w2c"], dtype=np.float64)
        return cls(bool(data["success"]), str(data.get("reason", "")), w2c,
                   float(data.get("confidence") or 0.0), dict(data.get("timing_ms", {})), data)


def _image_file(image: str | os.PathLike[str] | bytes | np.ndarray) -> tuple[str, bytes, str]:
    """``(filename, bytes, content type)`` of an image given as a path, bytes or an array."""
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        mime = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
        return path.name, path.read_bytes(), mime
    if isinstance(image, (bytes, bytearray)):
        return "image", bytes(image), "application/octet-stream"
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return "image.png", buf.getvalue(), "image/png"


def _intrinsics(camera: Camera | dict[str, float]) -> str:
    if isinstance(camera, Camera):
        camera = {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
                  "width": camera.width, "height": camera.height}
    return json.dumps(camera)


class Client:
    """HTTP client of one ``stdloc serve`` instance.

    Args:
        base_url: e.g. ``"http://127.0.0.1:8000"``.
        api_key: sent as ``Authorization: Bearer KEY`` (None: no key).
        timeout: seconds per HTTP request.
        attempts: tries per call when the service answers 503 (1: never retry).
        max_retry_wait: longest wait between tries, whatever ``Retry-After`` asks (seconds).
        retry_timeout: longest time one call may spend retrying (seconds).
        transport: an ``httpx`` transport (tests: ``httpx.ASGITransport(app)``).
    """

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 120.0,
                 transport: httpx.BaseTransport | None = None, *, attempts: int = 5,
                 max_retry_wait: float = 30.0, retry_timeout: float = 300.0) -> None:
        if attempts < 1:
            raise ValueError(f"attempts must be >= 1, got {attempts}")
        headers = {} if api_key is None else {"Authorization": f"Bearer {api_key}"}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout,
                                  transport=transport)
        self._attempts = attempts
        self._max_wait = max_retry_wait
        self._retry_timeout = retry_timeout
        self._maps: list[dict[str, Any]] | None = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _check(self, response: httpx.Response) -> dict[str, Any]:
        try:
            data = response.json()
        except ValueError:
            data = {}
        if response.status_code >= 400:
            err = data.get("error", {}) if isinstance(data, dict) else {}
            raise ServiceError(response.status_code, err.get("code", "http_error"),
                               err.get("message", response.text[:200]),
                               parse_retry_after(response.headers.get("retry-after")))
        return data

    def _retry_wait(self, exc: Exception) -> bool | float:
        """stamina's backoff hook: retry a 503 after its Retry-After (capped)."""
        if not isinstance(exc, ServiceError) or exc.status != 503:
            return False
        if exc.retry_after is None:
            return True  # stamina's exponential backoff
        return min(exc.retry_after, self._max_wait)

    def _request(self, method: str, url: str, **kwargs: Any) -> dict[str, Any]:
        """One call, retried on 503 (class docstring)."""
        for attempt in stamina.retry_context(on=self._retry_wait, attempts=self._attempts,
                                             timeout=self._retry_timeout,
                                             wait_max=self._max_wait):
            with attempt:
                return self._check(self._http.request(method, url, **kwargs))
        raise AssertionError("unreachable: stamina re-raises the last error")

    def health(self) -> dict[str, Any]:
        """``GET /healthz`` (liveness; never retried)."""
        return self._check(self._http.get("/healthz"))

    def ready(self) -> bool:
        """Whether ``GET /readyz`` answers 200 (every map warmed up; never retried)."""
        return self._http.get("/readyz").status_code == 200

    def maps(self, refresh: bool = False) -> list[dict[str, Any]]:
        """The loaded maps (``GET /v1/maps``), fetched once and cached (``refresh``: again)."""
        if self._maps is None or refresh:
            self._maps = self._request("GET", "/v1/maps")["maps"]
        return list(self._maps)

    def localize(self, image: str | os.PathLike[str] | bytes | np.ndarray,
                 camera: Camera | dict[str, float], prior_w2c: np.ndarray | None = None, *,
                 map_name: str | None = None, timeout_s: float | None = None) -> RemoteResult:
        """Localize one image, like :meth:`stdloc.localize.Localizer.localize`.

        Args:
            image: a JPEG/PNG path, its bytes, or an RGB array. # [H, W, 3]
            camera: its intrinsics (a :class:`Camera` of the image's size, or
                ``{"fx", "fy", "cx", "cy"}``).
            prior_w2c: tracking mode's pose prior. # [4, 4]
            map_name: which map (default: the service's only one).
            timeout_s: the service's deadline for this request (``X-Request-Timeout``;
                None: the server's own).

        Raises:
            ServiceError: the service refused the request (status and code say why; a 503
                only once the retries are spent).
        """
        if map_name is None:
            names = [m["name"] for m in self.maps()]
            if len(names) != 1:
                raise ValueError(f"the service serves {len(names)} maps ({names}); pass "
                                 "map_name")
            map_name = names[0]
        data: dict[str, str] = {"intrinsics": _intrinsics(camera)}
        if prior_w2c is not None:
            data["prior_w2c"] = json.dumps(np.asarray(prior_w2c, dtype=float).tolist())
        headers = {} if timeout_s is None else {"X-Request-Timeout": f"{timeout_s:g}"}
        answer = self._request("POST", f"/v1/maps/{quote(map_name, safe='')}/localize",
                               data=data, files={"image": _image_file(image)},
                               headers=headers)
        return RemoteResult.from_json(answer)
