"""The HTTP API (FastAPI; the OpenAPI document is at ``/openapi.json``, its pages at ``/docs``)
and the web page at ``/``. Every error is ``{"error": "one line"}`` with its status."""

from __future__ import annotations

import json
import logging
import re
from importlib.resources import files
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Query, Request
from fastapi import Path as FastPath
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect

from .. import __version__
from ..config import (
    METADATA_DEPTH,
    PAGE_MAX,
    ListConfig,
    QueryConfig,
    VerifyConfig,
    choices_of,
    default,
    kind_of_field,
    rule_of,
)
from ..errors import Error, ParameterError, ReadOnly, TooLarge
from ..features import Upload
from .service import VIEW_SIDE, Service

#: HTTP status of each error code (others: 500).
STATUS = {"image": 400, "parameter": 400, "not_image": 415, "too_large": 413, "not_found": 404,
          "busy": 503, "unavailable": 503, "moved": 503, "read_only": 403, "unauthorized": 401}
STATIC = files("vocabtree.serve") / "static"
IMAGE_BODY = {"content": {
    "multipart/form-data": {"schema": {"type": "object", "required": ["image"],
                                       "properties": {"image": {"type": "string", "format": "binary"}}}},
    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
    "image/*": {"schema": {"type": "string", "format": "binary"}}}, "required": True}
UPLOAD_BODY = {"content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["images"],
    "properties": {"images": {"type": "array", "items": {"type": "string", "format": "binary"}},
                   "name": {"type": "array", "items": {"type": "string"},
                            "description": "the name of each image, in order (default: its file name)"},
                   "metadata": {"type": "array", "items": {"type": "string"},
                                "description": "a JSON object per image, in order"}}}}},
    "required": True}


log = logging.getLogger(__name__)


class Unauthorized(Error):
    """A write without the right key."""

    code = "unauthorized"


def create_app(service: Service) -> FastAPI:
    """The application over ``service`` (limits from its :class:`~vocabtree.config.ServeConfig`)."""
    # the API's pages (/docs, /redoc) from assets in fastapi-offline's package, not from a CDN
    app = FastAPIOffline(title="vocabtree", version=__version__,
                         description="Image retrieval and place recognition over one vocabtree database.")
    app.state.service = service
    app.add_middleware(BodyLimit, max_bytes=int(service.config.max_upload_mb * 1024 * 1024))
    app.add_middleware(EmptyParameters)
    _errors(app, service)
    _reading(app, service)
    _writing(app, service)
    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(str(STATIC / "index.html"))

    return app


def _errors(app: FastAPI, service: Service) -> None:
    def answer(status: int, message: str, headers: dict | None = None) -> JSONResponse:
        return JSONResponse({"error": message}, status_code=status, headers=headers)

    @app.exception_handler(Error)
    async def vocabtree_error(request: Request, e: Error) -> JSONResponse:
        status = STATUS.get(e.code, 500)
        headers = {"Retry-After": str(service.config.retry_after)} if status == 503 else (
            {"WWW-Authenticate": "Bearer"} if status == 401 else None)
        if status in (401, 403):
            await _drain(request)  # a client still sending its body reads the answer, not a reset
        return answer(status, service.public(str(e)), headers)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, e: Exception) -> JSONResponse:
        log.exception("%s %s failed", request.method, request.url.path)
        return answer(500, f"{request.url.path}: internal error ({type(e).__name__}); see the server log")

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, e: RequestValidationError) -> JSONResponse:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()) if p not in ("query", "path", "body"))
        return answer(400, f"{where or 'request'}: {first.get('msg', 'invalid')}")

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, e: HTTPException) -> JSONResponse:
        return answer(e.status_code, f"{request.url.path}: {e.detail}")


def _reading(app: FastAPI, service: Service) -> None:
    @app.get("/api/health", summary="Liveness, the number of images, and the shards that are down")
    def health() -> JSONResponse:
        down = service.db.unavailable()
        if down:  # 503: a balancer sends the traffic elsewhere until the shards are back
            return JSONResponse({"status": "degraded", "unavailable": [service.public(m) for m in down]},
                                status_code=503, headers={"Retry-After": str(service.config.retry_after)})
        return JSONResponse({"status": "ok", "images": len(service.current()), "unavailable": []})

    @app.get("/api/info", summary="What `vocabtree info` says, and whether writes are accepted")
    def info() -> dict:
        return service.info()

    @app.post("/api/query", summary="The database images most similar to one image",
              openapi_extra={"requestBody": IMAGE_BODY})
    async def query(request: Request, cfg: Annotated[QueryConfig, Depends(query_options)]) -> dict:
        """The image as multipart field ``image`` or as the raw body; every option of ``vocabtree
        query`` as a parameter of the same name (its range the same rule). The results are those of
        ``vocabtree query --json``, each with ``width``, ``height``, ``thumbnail`` and ``view``; with
        ``verify`` also ``matches`` (inlier pixel coordinates: query x, y, result x, y) and
        ``polygon`` (the query's corners in the result, through a verified homography, else null) and
        ``reranked`` (why it ranks above a result that scores more: "inliers", "consensus", or null).
        ``whole``: rank by whole-image descriptors ("only") or add them ("fuse"), as ``query --whole``."""
        data, name = await _image_of(request)
        return await run_in_threadpool(service.query, data, name, cfg)

    @app.get("/api/images", summary="The catalogue, by id")
    def images(offset: Annotated[int, ranged(ListConfig, "offset")] = 0,
               limit: Annotated[int | None, ranged(ListConfig, "limit", hi=PAGE_MAX)] = None) -> dict:
        return service.images(ListConfig(offset=offset, limit=limit))

    @app.get("/api/images/{image_id}", summary="One image: catalogue row and metadata")
    def image(image_id: ImageId) -> dict:
        return service.image(image_id_of(image_id))

    @app.get("/api/images/{image_id}/thumbnail", summary="JPEG, longer side at most 256 px (made once)",
             response_class=Response)
    def thumbnail(image_id: ImageId) -> Response:
        return _jpeg(service.picture(image_id_of(image_id)))

    @app.get("/api/images/{image_id}/view", summary="JPEG, longer side at most 1024 px (made once)",
             response_class=Response)
    def view(image_id: ImageId) -> Response:
        return _jpeg(service.picture(image_id_of(image_id), VIEW_SIDE))

    @app.get("/api/images/{image_id}/file", summary="The image's own bytes", response_class=Response)
    def original(image_id: ImageId) -> Response:
        data, media = service.original(image_id_of(image_id))
        return Response(data, media_type=media)


def _writing(app: FastAPI, service: Service) -> None:
    def key(request: Request) -> None:
        if not service.writable:
            raise ReadOnly("this server is read-only: it was started without an API key")
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise Unauthorized("writes need the header 'Authorization: Bearer KEY'")
        if not service.key_matches(token.strip()):
            raise Unauthorized("wrong API key")

    @app.post("/api/images", summary="Add images (needs the key)", dependencies=[Depends(key)],
              openapi_extra={"requestBody": UPLOAD_BODY})
    async def add(request: Request) -> dict:
        """Answers ``{"ids": [...], "skipped": [{"name", "error", "code"}], "duplicates":
        [{"name", "id"}]}``; when no upload could be added, the first one's error (4xx)."""
        uploads = await _uploads_of(request)
        return await run_in_threadpool(service.add, uploads)

    @app.delete("/api/images/{image_id}", summary="Remove an image (needs the key)",
                dependencies=[Depends(key)])
    def remove(image_id: ImageId) -> dict:
        return service.remove(image_id_of(image_id))


def _listed(cls: type, name: str) -> str:
    """A parameter's values, from its setting's list (:func:`~vocabtree.config.rules.one_of`)."""
    return "one of " + ", ".join(choices_of(cls, name) or ())


def query_options(
        top: Annotated[int, ranged(QueryConfig, "top", hi=PAGE_MAX)] = default(QueryConfig, "top"),
        score: Annotated[str | None, Query(description=_listed(QueryConfig, "score") + " (default: the "
                                           "database's)")] = default(QueryConfig, "score"),
        stop_words: Annotated[int, ranged(QueryConfig, "stop_words")] = default(QueryConfig, "stop_words"),
        min_score: Annotated[float | None, ranged(QueryConfig, "min_score")]
        = default(QueryConfig, "min_score"),
        embed_top: Annotated[int, ranged(QueryConfig, "embed_top")] = default(QueryConfig, "embed_top"),
        embed_weight: Annotated[float, ranged(QueryConfig, "embed_weight")]
        = default(QueryConfig, "embed_weight"),
        verify: bool = default(QueryConfig, "verify"),
        verify_top: Annotated[int, ranged(QueryConfig, "verify_top", hi=PAGE_MAX)]
        = default(QueryConfig, "verify_top"),
        patience: Annotated[int, ranged(QueryConfig, "patience")] = default(QueryConfig, "patience"),
        min_inliers: Annotated[int, ranged(VerifyConfig, "min_inliers")]
        = default(VerifyConfig, "min_inliers"),
        min_inliers_fundamental: Annotated[int, ranged(VerifyConfig, "min_inliers_fundamental")]
        = default(VerifyConfig, "min_inliers_fundamental"),
        expand: Annotated[int, ranged(QueryConfig, "expand")] = default(QueryConfig, "expand"),
        affine_views: Annotated[int, ranged(QueryConfig, "affine_views")]
        = default(QueryConfig, "affine_views"),
        whole: Annotated[str, Query(description="whole-image stage, " + _listed(QueryConfig, "whole")
                                    + " (a database made with --whole)")] = default(QueryConfig, "whole"),
) -> QueryConfig:
    """The query's settings from its URL parameters: ``vocabtree query``'s options, one for one
    (a value out of its setting's rule is a 400)."""
    verify_config = VerifyConfig(min_inliers=min_inliers, min_inliers_fundamental=min_inliers_fundamental)
    return QueryConfig(top=top, score=score, stop_words=stop_words, min_score=min_score, embed_top=embed_top,
                       embed_weight=embed_weight, verify=verify, verify_top=verify_top, patience=patience,
                       verify_config=verify_config, expand=expand, affine_views=affine_views, whole=whole)


#: An image id in a path: ASCII digits, as the ids are written (ids are never negative).
ImageId = Annotated[str, FastPath(description="an image id, as query and the catalogue give it")]


def image_id_of(text: str) -> int:
    """The id of a path's ``{image_id}``: ASCII digits only (``"-1"``, ``" 1"`` or ``"١"`` name no
    image: 400), any size (an id no image has is not found, never an overflow)."""
    if not re.fullmatch(r"[0-9]+", text):
        raise ParameterError(f"image id {text!r} is not ASCII digits")
    return int(text)


def ranged(cls: type, name: str, hi: float | None = None) -> Any:
    """The HTTP parameter of config field ``name``: its range from the field's rule (at most
    ``hi`` when given); floats finite (the config checks them again when it is made)."""
    lo, top = rule_of(cls, name)
    top = hi if top is None or (hi is not None and hi < top) else top
    return Query(ge=lo, le=top, allow_inf_nan=False) if kind_of_field(cls, name) is float \
        else Query(ge=lo, le=top)


async def _drain(request: Request) -> None:
    """Read and discard what is left of a request's body (the limit middleware still refuses an
    over-limit one)."""
    try:
        async for _ in request.stream():
            pass
    except (TooLarge, ClientDisconnect, RuntimeError):  # RuntimeError: already read
        pass


async def _image_of(request: Request) -> tuple[bytes, str]:
    """The query image: multipart field ``image``, or the raw body."""
    if request.headers.get("content-type", "").startswith("multipart/form-data"):
        form = await request.form()
        part = form.get("image")
        if not isinstance(part, UploadFile):
            raise ParameterError("multipart body without a file field 'image'")
        return await part.read(), part.filename or "<image>"
    return await request.body(), "<body>"


async def _uploads_of(request: Request) -> list[Upload]:
    """The uploads of a multipart body: files ``images``, with ``name`` and ``metadata`` in order."""
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise ParameterError("uploads are a multipart/form-data body with file fields 'images'")
    form = await request.form(max_files=1000, max_fields=2000)
    parts = [p for p in form.getlist("images") if isinstance(p, UploadFile)]
    if not parts:
        raise ParameterError("multipart body without file fields 'images'")
    names = [str(n) for n in form.getlist("name")]
    metas = [str(m) for m in form.getlist("metadata")]
    if len(names) > len(parts) or len(metas) > len(parts):
        raise ParameterError(f"{len(parts)} images but {len(names)} names and {len(metas)} metadata fields")
    out = []
    for i, part in enumerate(parts):
        name = names[i] if i < len(names) and names[i] else (part.filename or f"upload-{i}")
        out.append(Upload(name, await part.read(), _metadata(metas[i], name) if i < len(metas) else None))
    return out


def _metadata(text: str, name: str) -> dict | None:
    """An upload's metadata: a JSON object nested at most :data:`METADATA_DEPTH` deep."""
    if not text.strip():
        return None
    if _depth(text) > METADATA_DEPTH:
        raise ParameterError(f"{name}: metadata nested deeper than {METADATA_DEPTH} levels")
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ParameterError(f"{name}: metadata is not JSON ({e.msg} at character {e.pos})") from None
    if not isinstance(value, dict):
        raise ParameterError(f"{name}: metadata must be a JSON object")
    return value


def _depth(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` in JSON text, strings skipped (counted before
    parsing: Python's parser recurses, and 100,000 levels overflow its stack)."""
    deepest = level = 0
    for token in re.finditer(r'"(?:[^"\\]|\\.)*"|[\[{]|[\]}]', text):
        t = token.group()
        if t in "[{":
            level += 1
            deepest = max(deepest, level)
        elif t in "]}":
            level -= 1
    return deepest


def _jpeg(data: bytes) -> Response:
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


class EmptyParameters:
    """ASGI middleware: a query parameter given empty (``min_score=``, as an HTML form sends an
    unfilled field) is left out, so it takes its default."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and scope.get("query_string"):
            kept = [p for p in scope["query_string"].split(b"&") if p and not p.endswith(b"=")]
            scope = {**scope, "query_string": b"&".join(kept)}
        return await self.app(scope, receive, send)


class BodyLimit:
    """ASGI middleware: a body over ``max_bytes`` gets 413, unread when its length is declared,
    else as soon as the count passes the limit."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    def _too_large(self) -> str:
        return f"request body over the limit of {self.max_bytes / 2**20:g} MB (--max-upload-mb)"

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length", b"")
        if length.isdigit() and int(length) > self.max_bytes:
            response = JSONResponse({"error": self._too_large()}, status_code=413,
                                    headers={"Connection": "close"})
            return await response(scope, receive, send)
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                raise TooLarge(self._too_large())
            return message

        return await self.app(scope, counted, send)
