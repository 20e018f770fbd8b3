"""A localize request's HTTP side: its timeout header, what its headers alone refuse, and
its multipart form read within the body limit."""

from __future__ import annotations

import math
from typing import Any

from fastapi import Request
from starlette.datastructures import UploadFile
from starlette.requests import ClientDisconnect

from stdloc.service.inputs import InputError

__all__ = ["FORM_FIELDS", "TIMEOUT_HEADER", "check_headers", "parse_form", "read_body",
           "request_timeout"]

#: The localize form's fields.
FORM_FIELDS = ("image", "intrinsics", "camera", "prior_w2c")

#: Header a client sets to ask for a shorter deadline than the server's (seconds).
TIMEOUT_HEADER = "x-request-timeout"


def request_timeout(request: Request, limit: float) -> float:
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


def check_headers(request: Request, limit: int) -> None:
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


async def read_body(request: Request, limit: int) -> bytes:
    """The request body, refused (413) as soon as it exceeds ``limit`` bytes (a declared
    length was checked by :func:`check_headers`)."""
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


async def parse_form(request: Request, limit: int) -> dict[str, Any]:
    """The multipart form's fields (``image`` as bytes, the others as text; the content type
    was checked by :func:`check_headers`)."""
    body = await read_body(request, limit)

    async def replay() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, replay).form(max_files=1, max_fields=8)
    except Exception as err:  # starlette raises its own parser errors
        raise InputError(400, "invalid_form", f"the multipart body cannot be parsed ({err})"
                         ) from err
    fields: dict[str, Any] = {}
    for key, value in form.multi_items():
        if key not in FORM_FIELDS:
            raise InputError(422, "unknown_field", f"unknown form field {key!r}; accepted: "
                             f"{', '.join(FORM_FIELDS)}")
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
