"""The OpenAPI 3.1 document of the REST API, in a form that generators and fuzzers can use.

FastAPI documents what a route declares; ``POST /v1/localize`` reads its body itself (JSON or
multipart), so its request body is described here: every schema is a named entry of
``components.schemas`` with resolvable ``$ref`` values, both media types are documented (the
multipart ``request`` part required), and the three entry modes have examples. Every error
answer is documented as ``application/problem+json`` with the :class:`Problem` schema, and
limits that are settings (``max_detections``) are written into the served schema.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from service.api.schemas import (
    MAX_SESSION_FRAMES,
    LocalizeMultipart,
    LocalizeRequest,
    LocalizeSessionMultipart,
    LocalizeSessionRequest,
    Problem,
)
from service.api.settings import Settings

PROBLEM = "application/problem+json"
REF = "#/components/schemas/{model}"

#: What each error status means on this API (the stable codes are in the problem's ``code``).
ERROR_DESCRIPTIONS = {
    400: "malformed body: `malformed_json`, `malformed_image`, `malformed_multipart`, "
         "`body_incomplete`",
    401: "missing, unknown or several API keys: `unauthorized`",
    404: "`unknown_scene` (or an unknown route)",
    405: "method not allowed on this route",
    408: "`body_timeout`: the body did not arrive within `body_idle_timeout_s` a chunk or "
         "`body_timeout_s` in all",
    413: "over a limit: `body_too_large`, `image_too_large`, `image_too_complex`, "
         "`too_many_detections`, `too_many_frames` (sessions)",
    415: "`unsupported_media_type` (not JSON or multipart), `not_an_image`",
    422: "invalid values: `invalid_request` (with the failing fields), `image_size_mismatch`, "
         "`unsupported_image`, `image_required`, `scene_required`, `no_detector`, "
         "`no_predictor`, `image_without_frame` (sessions)",
    503: "`overloaded` (with `Retry-After`), `shutting_down`, `no_scenes`",
}


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """FastAPI ``responses=`` entries documenting ``statuses`` as problem documents."""
    return {s: {"description": ERROR_DESCRIPTIONS[s],
                "content": {PROBLEM: {"schema": {"$ref": REF.format(model="Problem")}}}}
            for s in statuses}


def _tiny_png_b64() -> str:
    """A 64×48 grey PNG (a few hundred bytes): the image entry mode's example."""
    ok, data = cv2.imencode(".png", np.full((48, 64), 128, np.uint8))
    assert ok
    return base64.b64encode(data.tobytes()).decode()


_CAMERA = {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 319.5, "cy": 239.5}

#: The examples of the three entry modes (the first is ``examples/localize_tabletop.json``).
EXAMPLES: dict[str, dict[str, Any]] = {
    "ellipses": {
        "summary": "Ready ellipses: only the pose runs",
        "value": {"scene": "tabletop", "camera": _CAMERA, "detections": [
            {"label": "mug", "ellipse": {"center": [291.368, 300.307],
                                         "axes": [35.756, 31.751], "angle": -1.0095}},
            {"label": "mug", "ellipse": {"center": [453.908, 223.626],
                                         "axes": [32.697, 29.868], "angle": -1.0912}},
            {"label": "bowl", "ellipse": {"center": [250.198, 187.427],
                                          "axes": [52.912, 42.149], "angle": -0.1423}},
            {"label": "bottle", "ellipse": {"center": [144.889, 239.621],
                                            "axes": [66.316, 31.175], "angle": 1.2283}},
            {"label": "book", "ellipse": {"center": [336.56, 178.989],
                                          "axes": [67.428, 50.393], "angle": -0.392}},
            {"label": "can", "ellipse": {"center": [443.02, 309.852],
                                         "axes": [33.44, 26.789], "angle": -1.3434}}],
                  "request_id": "example-1"},
    },
    "boxes": {
        "summary": "Boxes with the inscribed-ellipse baseline (no image needed)",
        "value": {"scene": "tabletop", "camera": _CAMERA, "ellipse_mode": "inscribed",
                  "detections": [  # the boxes of the outlines above
                      {"label": "mug", "box": [258.4, 265.6, 324.3, 335.0]},
                      {"label": "mug", "box": [423.4, 191.5, 484.4, 255.7]},
                      {"label": "bowl", "box": [197.5, 145.0, 302.9, 229.8]},
                      {"label": "bottle", "box": [108.0, 176.3, 181.7, 303.0]},
                      {"label": "book", "box": [271.3, 125.8, 401.8, 232.2]},
                      {"label": "can", "box": [415.9, 276.7, 470.2, 343.0]}]},
    },
    "image": {
        "summary": "An image alone: the scene's detector, then its ellipse predictor",
        "value": {"scene": "demo", "image": _tiny_png_b64(),
                  "camera": {"width": 64, "height": 48, "fx": 60.0, "fy": 60.0, "cx": 31.5,
                             "cy": 23.5}},
    },
}


def _session_example() -> dict[str, Any]:
    """``examples/localize_session_demo.json``: three ARKit frames of one object each."""
    path = Path(__file__).parent / "examples" / "localize_session_demo.json"
    return {"arkit": {"summary": "Three frames of the demo map, one object each, as ARKit "
                      "tracks them (OpenGL camera axes, y up)",
                      "value": json.loads(path.read_text())}}


def _request_bodies(max_detections: int
                    ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """The localize and session request bodies and the component schemas they reference."""
    _, top = models_json_schema([(LocalizeRequest, "validation"),
                                 (LocalizeMultipart, "validation"),
                                 (LocalizeSessionRequest, "validation"),
                                 (LocalizeSessionMultipart, "validation"),
                                 (Problem, "serialization")], ref_template=REF)
    schemas: dict[str, Any] = top["$defs"]
    for name in ("LocalizeRequest", "LocalizeFields", "SessionFrameRequest",
                 "SessionFrameFields"):
        detections = schemas[name]["properties"]["detections"]
        for option in detections["anyOf"]:
            if option.get("type") == "array":
                option["maxItems"] = max_detections
    for name in ("LocalizeSessionRequest", "LocalizeSessionFields"):
        schemas[name]["properties"]["frames"]["maxItems"] = MAX_SESSION_FRAMES
    images = [f"image_{i}" for i in range(MAX_SESSION_FRAMES)]
    multipart = schemas["LocalizeSessionMultipart"]["properties"]
    for name in images[1:]:
        multipart[name] = {**multipart["image_0"], "description": f"frame {name[6:]}'s image"}
    session = {"required": True, "content": {
        "application/json": {"schema": {"$ref": REF.format(model="LocalizeSessionRequest")},
                             "examples": _session_example()},
        "multipart/form-data": {
            "schema": {"$ref": REF.format(model="LocalizeSessionMultipart")},
            "encoding": {"request": {"contentType": "application/json"},
                         **{name: {"contentType": "image/jpeg, image/png"}
                            for name in images}}}}}
    body = {"required": True, "content": {
        "application/json": {"schema": {"$ref": REF.format(model="LocalizeRequest")},
                             "examples": EXAMPLES},
        "multipart/form-data": {
            "schema": {"$ref": REF.format(model="LocalizeMultipart")},
            "encoding": {"request": {"contentType": "application/json"},
                         "image": {"contentType": "image/jpeg, image/png"}}}}}
    return body, session, schemas


#: The operations that need an API key when keys are on.
SECURED = (("/v1/localize", "post"), ("/v1/localize/session", "post"), ("/v1/scenes", "get"),
           ("/v1/scenes/{name}", "get"))


def build_openapi(app: FastAPI, settings: Settings, secured: bool = False) -> dict[str, Any]:
    """The served document: FastAPI's, with the localize body and problem answers filled in.

    With ``secured`` (API keys on), the key schemes (``Authorization: Bearer`` or
    ``X-API-Key``) are declared and required by the localize and scene operations.

    Raises:
        ValueError: when two models would publish different schemas under one name.
    """
    doc = get_openapi(title=app.title, version=app.version, description=app.description,
                      routes=app.routes)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    body, session, request_schemas = _request_bodies(settings.max_detections)
    for name, schema in request_schemas.items():
        if name in schemas and schemas[name] != schema:
            raise ValueError(f"OpenAPI schema {name!r} differs between request and response")
        schemas[name] = schema
    doc["paths"]["/v1/localize"]["post"]["requestBody"] = body
    doc["paths"]["/v1/localize/session"]["post"]["requestBody"] = session
    for path in doc["paths"].values():
        for operation in path.values():
            responses = operation["responses"]
            if "HTTPValidationError" in str(responses.get("422")):
                del responses["422"]  # FastAPI's default; our 422s are problems, declared
    for unused in ("HTTPValidationError", "ValidationError"):
        schemas.pop(unused, None)
    if secured:
        doc["components"]["securitySchemes"] = {
            "bearer": {"type": "http", "scheme": "bearer", "description": "the API key"},
            "apiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key"}}
        for path, method in SECURED:
            doc["paths"][path][method]["security"] = [{"bearer": []}, {"apiKey": []}]
    return doc


def install_openapi(app: FastAPI, settings: Settings, secured: bool = False) -> None:
    """Serve :func:`build_openapi`'s document at ``/openapi.json`` (built once)."""
    cache: dict[str, Any] = {}

    def openapi() -> dict[str, Any]:
        if not cache:
            cache.update(build_openapi(app, settings, secured))
        return cache

    app.openapi = openapi  # type: ignore[method-assign]
