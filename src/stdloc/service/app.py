"""The localization service: a FastAPI app over maps kept loaded (``stdloc serve``).

Endpoints (JSON; errors are ``{"error": {"code", "message"}}`` with a 4xx for every client
mistake, 503 when overloaded, 504 on a timeout; a 500 is a bug):

* ``POST /v1/maps/{name}/localize``: multipart form, ``image`` (JPEG/PNG file) and
  ``intrinsics`` (JSON ``{"fx", "fy", "cx", "cy"}`` in pixels of that image) or ``camera``
  (a COLMAP camera line); optional ``prior_w2c`` (tracking mode); optional header
  ``X-Request-Timeout: SECONDS`` (a deadline shorter than the server's). 200 with
  :meth:`~stdloc.localize.LocalizationResult.to_dict` plus ``map`` and ``image_size``; a
  localization that fails is a 200 with ``success: false`` and its ``reason``.
* ``GET /v1/maps``: ``{"maps": [{"name", "num_gaussians", "num_landmarks", "feature_dim",
  "extractor", "longest_edge", "tracking"}]}``.
* ``GET /healthz``: liveness, ``{"status": "ok"}``, no key needed.
* ``GET /readyz``: readiness, no key needed: 503 ``{"status": "warming", "maps": {...}}``
  until every map has run its warm-up localization (``create_app(..., warm_up=True)``),
  then 200 ``{"status": "ready"}``; ``"failed"`` names a map whose warm-up raised.
* ``GET /metrics``: Prometheus text (requests by route template and status, latency per
  stage, admitted and waiting requests, refusals, timeouts), from a registry owned by this
  app (no global state).

Security: every endpoint but the probes needs the API key (``Authorization: Bearer KEY`` or
``X-API-Key: KEY``, compared in constant time) unless the app is built without one.

Admission comes before work. A localize request is checked on its headers (map name, content
type, declared length, timeout header), then admitted first come, first served: at most
``max_queue`` requests hold a slot (their bodies read and decoded, on worker threads, their
localization running or waiting for one of ``workers`` threads) and at most ``max_waiting``
more wait for a slot with their bodies unread. Beyond that, or when no slot frees before the
request's deadline, the answer is 503 with ``Retry-After`` and nothing of the body was read.
Bodies above ``max_body_bytes`` are refused while they stream in (413), images above
``max_pixels`` before they are decoded (413).

A request that reaches its deadline gets 504, and its localization is cancelled: one not yet
started never starts, a running one stops at its next stage boundary
(:mod:`stdloc.localize.cancel`), and only then is its slot handed on.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import hmac
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from stdloc.jsonio import jsonable
from stdloc.localize import Localizer
from stdloc.localize.localizer import TIMING_KEYS
from stdloc.service.engines import LocalEngine, MapEngine
from stdloc.service.inputs import InputError, decode_image, parse_camera, parse_prior

__all__ = ["ServiceConfig", "create_app"]

logger = logging.getLogger(__name__)

_FORM_FIELDS = ("image", "intrinsics", "camera", "prior_w2c")
_STAGE_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


@dataclass(frozen=True)
class ServiceConfig:
    """Limits and security of the service.

    Attributes:
        api_key: the key clients must send (None: no authentication; ``stdloc serve`` allows
            that only on a loopback address).
        max_body_bytes: largest request body (413 above).
        max_pixels: largest decoded image, ``width * height`` (413 above; checked from the
            header, before decoding).
        min_image_side: smallest accepted image side (422 below).
        request_timeout_s: longest a request waits for its localization (504 after).
        max_queue: localizations admitted at once (bodies read; running or waiting for a
            worker).
        max_waiting: requests that may wait for admission beyond those, first come first
            served, bodies unread (503 with ``Retry-After`` beyond, or when the wait
            outlasts the request's timeout).
        workers: localization threads (1 on a 2-core machine: torch already uses both).
    """

    api_key: str | None = None
    max_body_bytes: int = 32 * 1024 * 1024
    max_pixels: int = 40_000_000
    min_image_side: int = 8
    request_timeout_s: float = 60.0
    max_queue: int = 8
    max_waiting: int = 32
    workers: int = 1

    def __post_init__(self) -> None:
        if self.api_key is not None and not self.api_key.strip():
            raise ValueError("ServiceConfig.api_key is empty; give a key or None")
        for name in ("max_body_bytes", "max_pixels", "min_image_side", "max_queue", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"ServiceConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_waiting < 0:
            raise ValueError(f"ServiceConfig.max_waiting must be >= 0, got {self.max_waiting}")
        if not self.request_timeout_s > 0:
            raise ValueError(f"ServiceConfig.request_timeout_s must be > 0, got "
                             f"{self.request_timeout_s}")


#: Routes that answer without the API key (probes).
_OPEN_ROUTES = ("/healthz", "/readyz")

#: The metrics label of a request whose path matches no route.
UNMATCHED_ROUTE = "<unmatched>"


def _route_template(app: FastAPI, scope: Mapping[str, Any]) -> str:
    """The template of the route ``scope`` matches (``/v1/maps/{name}/localize``), or
    :data:`UNMATCHED_ROUTE`: a bounded set of metric labels."""
    for route in app.router.routes:
        match, _ = route.matches(scope)
        if match == Match.FULL:
            return getattr(route, "path", UNMATCHED_ROUTE)
    return UNMATCHED_ROUTE


def _error(status: int, code: str, message: str,
           headers: Mapping[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status,
                        headers=dict(headers or {}))


class _Metrics:
    """The app's Prometheus metrics, in a registry of its own."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("stdloc_requests", "HTTP requests by endpoint and status",
                                ["endpoint", "status"], registry=self.registry)
        self.latency = Histogram("stdloc_request_seconds", "request latency by endpoint",
                                 ["endpoint"], buckets=_STAGE_BUCKETS, registry=self.registry)
        self.stages = Histogram("stdloc_stage_seconds", "localization time per pipeline stage",
                                ["stage"], buckets=_STAGE_BUCKETS, registry=self.registry)
        self.localizations = Counter("stdloc_localizations", "localizations by map and outcome",
                                     ["map", "success"], registry=self.registry)
        self.queue = Gauge("stdloc_queue_depth", "localizations admitted (running or waiting "
                           "for a worker)", registry=self.registry)
        self.waiting = Gauge("stdloc_admission_waiting", "requests waiting for admission "
                             "(bodies not read)", registry=self.registry)
        self.refused = Counter("stdloc_refused", "requests refused with 503 (overloaded)",
                               registry=self.registry)
        self.timeouts = Counter("stdloc_timeouts", "requests answered 504; their "
                                "localizations were cancelled", registry=self.registry)
        self.warm_up = Gauge("stdloc_warm_up_seconds", "seconds of each map's warm-up",
                             ["map"], registry=self.registry)


class _OverloadedError(Exception):
    """No admission slot and no room to wait for one."""


class _Admission:
    """First-come, first-served admission of localizations.

    At most ``slots`` requests are admitted at once (their bodies read, their localization
    running or waiting for a worker); at most ``max_waiting`` more wait for a slot in arrival
    order, their bodies not yet read (a waiting request costs a connection, not its upload).
    A freed slot goes to the oldest waiter, so a client that was just served cannot overtake
    one that has been waiting. Runs on the event loop; :meth:`release_threadsafe` is for
    worker threads.
    """

    def __init__(self, slots: int, max_waiting: int, metrics: _Metrics) -> None:
        self._free = slots
        self._max_waiting = max_waiting
        self._waiters: collections.deque[asyncio.Future[bool]] = collections.deque()
        self._metrics = metrics
        self.slots = slots
        self.loop: asyncio.AbstractEventLoop | None = None

    @property
    def admitted(self) -> int:
        return self.slots - self._free

    @property
    def waiting(self) -> int:
        return len(self._waiters)

    def _update(self) -> None:
        self._metrics.queue.set(self.admitted)
        self._metrics.waiting.set(self.waiting)

    async def acquire(self, timeout: float) -> bool:
        """Take a slot, waiting at most ``timeout`` seconds for one (False: timed out).

        Raises:
            _OverloadedError: no slot free and ``max_waiting`` requests already wait.
        """
        self.loop = asyncio.get_running_loop()
        if self._free > 0 and not self._waiters:
            self._free -= 1
            self._update()
            return True
        if self.waiting >= self._max_waiting or timeout <= 0:
            raise _OverloadedError
        waiter: asyncio.Future[bool] = self.loop.create_future()
        self._waiters.append(waiter)
        self._update()
        try:
            await asyncio.wait_for(asyncio.shield(waiter), timeout)
        except asyncio.TimeoutError:
            pass
        except BaseException:  # the request was cancelled while it waited
            if waiter.done() and not waiter.cancelled():
                self.release()  # it had just been handed a slot: pass it on
            raise
        finally:
            self._leave(waiter)
        return waiter.done() and not waiter.cancelled()  # handed a slot, maybe as time ran out

    def _leave(self, waiter: asyncio.Future[bool]) -> None:
        """Take ``waiter`` out of the line (release() already did if it handed it a slot)."""
        if not waiter.done():
            waiter.cancel()
        with contextlib.suppress(ValueError):
            self._waiters.remove(waiter)
        self._update()

    def release(self) -> None:
        """Free a slot: hand it to the oldest waiter, else keep it."""
        if self._waiters:  # every waiter in the line is pending (they leave on exit)
            self._waiters.popleft().set_result(True)
            self._update()
            return
        self._free += 1
        self._update()

    def release_threadsafe(self) -> None:
        """:meth:`release` from any thread (a finished job's callback)."""
        if self.loop is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.release)


class _Workers:
    """The localization threads, and the running mean of a job's seconds (Retry-After)."""

    def __init__(self, workers: int) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(workers, "stdloc-localize")
        self.workers = workers
        self.mean_s = 1.0

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        def run() -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self.mean_s = 0.8 * self.mean_s + 0.2 * (time.perf_counter() - t0)

        return self._pool.submit(run)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _discard_outcome(future: asyncio.Future) -> None:
    """Retrieve a given-up job's outcome (its cancellation), so nothing logs it as lost."""
    if not future.cancelled():
        future.exception()


#: Header a client sets to ask for a shorter deadline than the server's (seconds).
TIMEOUT_HEADER = "x-request-timeout"


def _request_timeout(request: Request, limit: float) -> float:
    """The request's deadline in seconds: ``X-Request-Timeout`` capped at ``limit``."""
    text = request.headers.get(TIMEOUT_HEADER)
    if text is None:
        return limit
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise InputError(422, "invalid_header", f"header 'X-Request-Timeout' must be a "
                         f"positive number of seconds, got {text!r}")
    return min(value, limit)


def _check_headers(request: Request, limit: int) -> None:
    """What the headers alone refuse, before any admission: the content type and a declared
    length above ``limit``."""
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith(("multipart/form-data", "application/x-www-form-urlencoded")):
        raise InputError(415, "unsupported_media_type",
                         f"expected a multipart/form-data body, got content type {ctype!r}")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise InputError(413, "payload_too_large",
                         f"request body of {declared} bytes exceeds the limit of {limit}")


async def _read_body(request: Request, limit: int) -> bytes:
    """The request body, refused (413) as soon as it exceeds ``limit`` bytes (a declared
    length was checked by :func:`_check_headers`)."""
    body = bytearray()
    try:
        async for chunk in request.stream():
            body += chunk
            if len(body) > limit:
                raise InputError(413, "payload_too_large",
                                 f"request body exceeds the limit of {limit} bytes")
    except ClientDisconnect as err:  # nobody to answer; not a server error
        raise InputError(400, "client_disconnected", "the client closed the connection "
                         "before its body was complete") from err
    return bytes(body)


async def _parse_form(request: Request, limit: int) -> dict[str, Any]:
    """The multipart form's fields (``image`` as bytes, the others as text; the content type
    was checked by :func:`_check_headers`)."""
    body = await _read_body(request, limit)

    async def replay() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, replay).form(max_files=1, max_fields=8)
    except Exception as err:  # starlette raises its own parser errors
        raise InputError(400, "invalid_form", f"the multipart body cannot be parsed ({err})"
                         ) from err
    fields: dict[str, Any] = {}
    for key, value in form.multi_items():
        if key not in _FORM_FIELDS:
            raise InputError(422, "unknown_field", f"unknown form field {key!r}; accepted: "
                             f"{', '.join(_FORM_FIELDS)}")
        if key == "image":
            if not isinstance(value, UploadFile):
                raise InputError(422, "invalid_field", "field 'image' must be a file upload, "
                                 "not a text value")
            fields[key] = await value.read()
        elif isinstance(value, UploadFile):
            raise InputError(422, "invalid_field", f"field {key!r} must be a text value, not "
                             "a file")
        else:
            fields[key] = value
    await form.close()
    if "image" not in fields:
        raise InputError(422, "missing_field", "missing the form field 'image' (a JPEG or "
                         "PNG file)")
    return fields


def _engines(localizers: Mapping[str, Localizer | MapEngine]) -> dict[str, MapEngine]:
    return {name: LocalEngine(m) if isinstance(m, Localizer) else m
            for name, m in localizers.items()}


def create_app(localizers: Mapping[str, Localizer | MapEngine],
               config: ServiceConfig | None = None, *, warm_up: bool = False) -> FastAPI:
    """The service over ``localizers`` (map name -> a loaded :class:`Localizer`, or any
    :class:`~stdloc.service.engines.MapEngine`).

    Args:
        warm_up: at startup, run one localization per map on the worker threads (kernels
            built, caches filled) before ``/readyz`` answers 200; without it the app is
            ready at once.
    """
    config = ServiceConfig() if config is None else config
    if not localizers:
        raise ValueError("create_app needs at least one map")
    engines = _engines(localizers)
    infos = {name: engine.info() for name, engine in engines.items()}
    metrics = _Metrics()
    admission = _Admission(config.max_queue, config.max_waiting, metrics)
    workers = _Workers(config.workers)
    readiness: dict[str, str] = {name: "warming" if warm_up else "ready" for name in engines}
    key = None if config.api_key is None else config.api_key.strip().encode()

    def start_warm_up() -> None:
        for name, engine in engines.items():
            def job(name: str = name, engine: MapEngine = engine) -> None:
                try:
                    seconds = engine.warm_up()
                except Exception:
                    logger.exception("warm-up of map %r failed", name)
                    readiness[name] = "failed"
                    return
                readiness[name] = "ready"
                metrics.warm_up.labels(name).set(seconds)
                logger.info("map %r warmed up in %.1f s", name, seconds)
            workers.submit(job)

    app = FastAPI(title="stdloc", description="visual relocalization service",
                  docs_url=None, redoc_url=None)
    if warm_up:
        app.router.add_event_handler("startup", start_warm_up)
    app.router.add_event_handler("shutdown", workers.shutdown)
    app.state.maps = engines
    app.state.metrics = metrics
    app.state.readiness = readiness

    def authorized(request: Request) -> bool:
        if key is None:
            return True
        given = request.headers.get("x-api-key")
        auth = request.headers.get("authorization", "")
        if given is None and auth[:7].lower() == "bearer ":
            given = auth[7:]
        return given is not None and hmac.compare_digest(given.strip().encode(), key)

    @app.middleware("http")
    async def count_and_authorize(request: Request, call_next: Any) -> Response:
        t0 = time.perf_counter()
        # labelled by route template, never by the raw path: a caller cannot create series
        endpoint = _route_template(app, request.scope)
        if request.url.path not in _OPEN_ROUTES and not authorized(request):
            response: Response = _error(401, "unauthorized",
                                        "missing or wrong API key (send 'Authorization: Bearer "
                                        "KEY' or 'X-API-Key: KEY')",
                                        {"WWW-Authenticate": "Bearer"})
        else:
            try:
                response = await call_next(request)
            except Exception:
                metrics.requests.labels(endpoint, "500").inc()
                raise
        metrics.requests.labels(endpoint, str(response.status_code)).inc()
        metrics.latency.labels(endpoint).observe(time.perf_counter() - t0)
        return response

    @app.exception_handler(InputError)
    async def input_error(_: Request, err: InputError) -> JSONResponse:
        return _error(err.status, err.code, err.message)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, err: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(err.status_code, "http_error")
        return _error(err.status_code, code, str(err.detail))

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, err: RequestValidationError) -> JSONResponse:
        return _error(422, "invalid_request", str(err.errors()))

    @app.exception_handler(Exception)
    async def internal_error(_: Request, err: Exception) -> JSONResponse:
        logger.exception("internal error")
        return _error(500, "internal", f"internal error ({type(err).__name__}); this is a bug")

    def retry_after() -> str:
        """Seconds until the admitted and waiting jobs should have drained."""
        queued = admission.admitted + admission.waiting + 1
        return str(max(1, math.ceil(workers.mean_s * queued / workers.workers)))

    @app.get("/healthz")
    async def healthz() -> dict[str, Any]:
        return {"status": "ok", "maps": len(engines)}

    @app.get("/readyz")
    async def readyz() -> Response:
        ready = all(state == "ready" for state in readiness.values())
        status = "ready" if ready else ("failed" if "failed" in readiness.values()
                                        else "warming")
        return JSONResponse({"status": status, "maps": dict(readiness)},
                            status_code=200 if ready else 503,
                            headers=None if ready else {"Retry-After": retry_after()})

    @app.get("/v1/maps")
    async def list_maps() -> dict[str, Any]:
        return {"maps": [{"name": name, **info} for name, info in infos.items()]}

    @app.get("/metrics")
    async def prometheus() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    def run_localize(name: str, image: Any, camera: Any, prior: Any,
                     cancel: threading.Event) -> dict[str, Any]:
        try:
            out = engines[name].localize(image, camera, prior, cancel.is_set)
        except ValueError as err:  # Localizer.localize's documented input errors
            raise InputError(422, "invalid_request", str(err)) from err
        timing = out["timing_ms"]
        for stage in TIMING_KEYS:
            if stage != "total" and timing.get(stage, 0.0) > 0:
                metrics.stages.labels(stage).observe(timing[stage] / 1e3)
        metrics.stages.labels("total").observe(timing["total"] / 1e3)
        metrics.localizations.labels(name, str(out["success"]).lower()).inc()
        return out

    def overloaded(message: str) -> JSONResponse:
        metrics.refused.inc()
        return _error(503, "overloaded", message, {"Retry-After": retry_after()})

    async def admitted_localize(name: str, request: Request, timeout: float, deadline: float
                                ) -> tuple[dict[str, Any], int, int] | JSONResponse:
        """Read, decode and localize a request that holds an admission slot; the slot is
        released when its job ends (a timed-out job at its next stage boundary)."""
        submitted = False
        try:
            fields = await _parse_form(request, config.max_body_bytes)
            image = await asyncio.to_thread(decode_image, fields["image"],
                                            max_pixels=config.max_pixels,
                                            min_side=config.min_image_side)
            height, width = image.shape[:2]
            camera = parse_camera(width, height, fields.get("intrinsics"), fields.get("camera"))
            prior = parse_prior(fields["prior_w2c"]) if "prior_w2c" in fields else None
            if prior is not None and not infos[name]["tracking"]:
                raise InputError(422, "tracking_unavailable", f"map {name!r} is served "
                                 "without the dense stage; tracking mode (prior_w2c) needs it")
            cancel = threading.Event()
            job = workers.submit(run_localize, name, image, camera, prior, cancel)
            job.add_done_callback(lambda _: admission.release_threadsafe())
            submitted = True
            pending = asyncio.wrap_future(job)
            try:
                done, _ = await asyncio.wait({pending},
                                             timeout=max(0.0, deadline - time.monotonic()))
            except asyncio.CancelledError:  # the client went away
                cancel.set()
                job.cancel()
                raise
            if not done:
                cancel.set()  # a running job stops at its next stage boundary
                job.cancel()  # a waiting one never starts
                pending.add_done_callback(_discard_outcome)
                metrics.timeouts.inc()
                return _error(504, "timeout", f"the request did not finish within {timeout:g} "
                              "s; its localization was cancelled")
            out = pending.result()
        finally:
            if not submitted:
                admission.release()
        return out, width, height

    @app.post("/v1/maps/{name}/localize")
    async def localize(name: str, request: Request) -> Response:
        timeout = _request_timeout(request, config.request_timeout_s)
        deadline = time.monotonic() + timeout
        if name not in engines:
            raise InputError(404, "unknown_map", f"no map named {name!r}; loaded: "
                             f"{', '.join(engines)}")
        _check_headers(request, config.max_body_bytes)
        try:  # admission before any byte of the body is read
            if not await admission.acquire(deadline - time.monotonic()):
                return overloaded(f"no localization slot became free within {timeout:g} s; "
                                  "retry later")
        except _OverloadedError:
            return overloaded(f"{config.max_queue} localizations are admitted and "
                              f"{config.max_waiting} wait; retry later")
        answer = await admitted_localize(name, request, timeout, deadline)
        if isinstance(answer, Response):
            return answer
        out, width, height = answer
        out.update({"map": name, "image_size": [width, height]})
        return JSONResponse(jsonable(out))

    return app
