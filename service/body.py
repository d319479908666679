"""Request bodies: the byte limit (checked while reading, and while inflating gzip), the upload budget and
deadlines (:mod:`tadp.service.uploads`), multipart forms, and the cloud decoders of
:mod:`tadp.core.cloud_formats` behind their media types."""

from __future__ import annotations

import asyncio
import email.parser
import email.policy
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import Request
from starlette.requests import ClientDisconnect

from tadp.core import cloud_formats
from tadp.core.cloud_formats import CloudFormat, CloudFormatError, CloudTooLarge, CloudUnsupported, DecodeLimits

from .errors import ApiError, ClientGone
from .uploads import UploadPolicy, upload_timeout

__all__ = ["Cloud", "read_body", "read_cloud_request", "MULTIPART"]

MULTIPART = "multipart/form-data"


@dataclass
class Cloud:
    """A decoded request: ``points [N, 4]`` float32 and the optional KITTI calib text of a form."""

    points: np.ndarray
    calib: str | None


async def read_body(request: Request, limit: int, policy: UploadPolicy) -> bytes:
    """The body, inflated if gzip-encoded, refused with 413 as soon as it passes ``limit`` bytes, read under the
    upload budget and deadlines of ``policy`` (:mod:`tadp.service.uploads`: 503 when the budget is spent, 408
    when the client is too slow)."""
    declared = request.headers.get("content-length")
    declared_bytes = None
    if declared is not None:
        try:
            declared_bytes = int(declared)
        except ValueError:
            raise ApiError(400, "bad_content_length", "Content-Length is not a number") from None
        if declared_bytes > limit:
            raise ApiError(413, "body_too_large", f"body of {declared} bytes exceeds the limit of {limit}")
    encoding = request.headers.get("content-encoding", "identity").lower()
    if encoding not in ("identity", "gzip"):
        raise ApiError(415, "unsupported_encoding", f"Content-Encoding {encoding!r}: use gzip or none")
    inflater = zlib.decompressobj(16 + zlib.MAX_WBITS) if encoding == "gzip" else None
    reserve = declared_bytes if declared_bytes is not None and inflater is None else limit
    chunks, size = [], 0
    with policy.budget.reserve(reserve):
        deadline = policy.deadline()
        stream = request.stream()
        while True:
            wait = deadline.wait_s()
            if wait <= 0:
                raise upload_timeout(deadline, declared_bytes)
            try:
                async with asyncio.timeout(wait):
                    chunk = await anext(stream)
            except StopAsyncIteration:
                break
            except TimeoutError:
                raise upload_timeout(deadline, declared_bytes) from None
            except ClientDisconnect:
                raise ClientGone() from None
            deadline.received_chunk(len(chunk))
            if inflater is not None:
                try:
                    chunk = inflater.decompress(chunk, limit - size + 1)
                except zlib.error:
                    raise ApiError(400, "bad_gzip", "the body is not valid gzip") from None
                if inflater.unconsumed_tail:
                    raise ApiError(413, "body_too_large", f"gzip body inflates past the limit of {limit} bytes")
            size += len(chunk)
            if size > limit:
                raise ApiError(413, "body_too_large", f"body exceeds the limit of {limit} bytes")
            chunks.append(chunk)
    if inflater is not None and not inflater.eof and size:
        raise ApiError(400, "bad_gzip", "the gzip body is truncated")
    return b"".join(chunks)


def _unsupported(what: str) -> ApiError:
    return ApiError(415, "unsupported_media_type",
                    f"{what}: use {', '.join(cloud_formats.media_types())} or {MULTIPART} with a file field named "
                    f"{', '.join('*' + s for s in cloud_formats.suffixes())}")


def _multipart(body: bytes, content_type: str) -> tuple[bytes, CloudFormat, str | None]:
    """The file field (bytes, format from its file name) and an optional ``calib`` field of a form."""
    message = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
        b"Content-Type: " + content_type.encode("latin1", "replace") + b"\r\n\r\n" + body)
    if not message.is_multipart():
        raise ApiError(422, "bad_multipart", "malformed multipart/form-data body")
    cloud, kind, calib = None, None, None
    for part in message.iter_parts():
        name = part.get_param("name", header="content-disposition")
        filename = part.get_filename()
        if part.is_multipart():
            raise ApiError(422, "bad_multipart", f"form field {name or filename!r} is itself a multipart body; "
                                                 f"send the cloud file as the field's content")
        payload = part.get_payload(decode=True) or b""
        if name == "calib":
            calib = payload.decode("utf-8", "replace")
        elif filename is not None:
            if cloud is not None:
                raise ApiError(422, "bad_multipart", "send one file field")
            kind = cloud_formats.format_for_suffix(Path(filename).suffix)
            if kind is None:
                raise _unsupported(f"file {Path(filename).name!r}")
            cloud = payload
    if cloud is None:
        raise ApiError(422, "bad_multipart", "the form has no file field")
    return cloud, kind, calib


async def read_cloud_request(request: Request, limits: DecodeLimits, policy: UploadPolicy) -> Cloud:
    """Read (under ``policy``), inflate and decode a ``POST /detect`` body by its Content-Type."""
    content_type = request.headers.get("content-type", "application/octet-stream")
    media = content_type.split(";")[0].strip().lower()
    kind = cloud_formats.format_for_media_type(media)
    if media != MULTIPART and kind is None:
        raise _unsupported(f"Content-Type {media!r}")
    body = await read_body(request, limits.max_bytes, policy)
    calib = None
    if media == MULTIPART:
        body, kind, calib = _multipart(body, content_type)
    try:
        points = cloud_formats.decode_cloud(body, kind, limits)
    except CloudTooLarge as error:
        raise ApiError(413, "cloud_too_large", str(error)) from None
    except CloudUnsupported as error:
        raise ApiError(415, "unsupported_media_type", str(error)) from None
    except CloudFormatError as error:
        raise ApiError(422, "bad_cloud", str(error)) from None
    return Cloud(points, calib)
