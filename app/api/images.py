"""Crop bytes: GET /api/images/<key>, cached by the browser for good (crops are never rewritten)."""

from __future__ import annotations

from typing import Any

from flask import Blueprint, Response, abort, request

from .. import auth, get_store
from . import context

bp = Blueprint("images", __name__)

MIME = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png",
        ".webp": "image/webp", ".bmp": "image/bmp"}


@bp.get("/images/<path:key>")
@auth.login_required
def get_image(key: str) -> Any:
    name = context.crop_name(key)
    suffix = "." + name.rsplit(".", 1)[-1].lower() if "." in name else ""
    if suffix not in MIME:
        abort(404, f"{key} is not a crop")
    data, etag = context.images().get(get_store(), name)
    resp = Response(data, mimetype=MIME[suffix])
    resp.set_etag(etag)
    # Crops are never rewritten: cache them for good (private: the API needs a session).
    resp.headers["Cache-Control"] = "private, max-age=31536000, immutable"
    resp.headers["X-Content-Type-Options"] = "nosniff"
    return resp.make_conditional(request)
