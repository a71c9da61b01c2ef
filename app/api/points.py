"""The keypoint template and the geometry warnings of six points, for the label page."""

from __future__ import annotations

from typing import Any

from flask import Blueprint, abort, jsonify

from conedata.schema import TEMPLATE, SchemaError, parse_annotation

from .. import auth, geom
from ..bodies import json_body
from ..errors import error_response

bp = Blueprint("points", __name__)


@bp.get("/template")
def template() -> Any:
    body = TEMPLATE.model_dump(mode="json")
    body["swap_code"] = geom.SWAP_CODE
    return jsonify(body)


@bp.post("/geometry")
@auth.login_required
def geometry() -> Any:
    """Warnings for six points: `{"keypoints", "visibility", "width", "height", "color"}`."""
    body = json_body()
    if not isinstance(body, dict):
        abort(400, "send a JSON object")
    try:
        ann = parse_annotation({
            "schema_version": 1, "status": "labeled", "keypoints": body.get("keypoints"),
            "visibility": body.get("visibility"), "color": body.get("color"),
        })
        width, height = body.get("width"), body.get("height")
        if width is not None and (not isinstance(width, int) or not isinstance(height, int)
                                  or width <= 0 or height <= 0):
            raise SchemaError(["width and height must be positive integers"])
    except SchemaError as e:
        return error_response(400, "invalid points", e.messages)
    return jsonify(geom.report(ann.keypoints or [], ann.visibility or [], width, height,
                               ann.color))
