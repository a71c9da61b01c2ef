"""What every API view asks of the running app: the crop a URL names, the claim queue, the
annotation index, the task router, the image cache, a crop's record and its stored annotation."""

from __future__ import annotations

from typing import Any

from flask import Response, abort, current_app

from conedata.bounded_json import load_json
from conedata.layout import IMAGES, annotation_key, crop_info_key, image_key
from conedata.schema import CropInfo, SchemaError, parse_annotation, parse_crop_info
from conedata.storage import NotFound, check_key

from .. import get_store
from ..claims import ClaimQueue
from ..errors import error_response
from ..index import AnnotationIndex
from ..tasks import Tasks
from .image_cache import ImageCache


def queue() -> ClaimQueue:
    return current_app.extensions["claims"]


def index() -> AnnotationIndex:
    return current_app.extensions["index"]


def tasks() -> Tasks:
    return current_app.extensions["tasks"]


def images() -> ImageCache:
    return current_app.extensions["image_cache"]


def crop_name(image: str) -> str:
    """The crop file name of `cone_img/<name>` or `<name>`; 400 for anything else."""
    name = image[len(IMAGES):] if image.startswith(IMAGES) else image
    if not name or "/" in name:
        abort(400, f"invalid image {image!r}: crops live directly under {IMAGES}")
    check_key(image_key(name))  # InvalidKey -> 400
    check_key(annotation_key(name))  # the longest key made from a name (".json" added)
    return name


def etag_header(etag: str) -> str:
    return f'"{etag}"'


def has_meta(name: str) -> bool:
    return queue().has_meta(name)


def crop_info(name: str) -> CropInfo:
    """The record `conedata crop` left in `crops/<name>.json` (frame, colour); empty if none."""
    if not has_meta(name):
        return CropInfo()
    try:
        data, _ = get_store().get(crop_info_key(name))
    except NotFound:
        return CropInfo()
    return parse_crop_info(data) or CropInfo()


def read_annotation(name: str) -> tuple[dict[str, Any], str] | None:
    try:
        data, etag = get_store().get(annotation_key(name))
    except NotFound:
        return None
    try:
        return parse_annotation(data).model_dump(mode="json"), etag
    except SchemaError as e:
        # A hand-edited file the schema refuses: show it raw so a reviewer can fix it.
        try:
            raw = load_json(data)
        except (ValueError, UnicodeDecodeError):
            raw = None
        return {"invalid": e.messages, "raw": raw}, etag


def conflict(name: str, message: str) -> Response:
    """412 with the annotation as it is stored now and its ETag, for the page to merge."""
    got = read_annotation(name)
    current, etag = got if got else (None, None)
    resp = error_response(412, message, current=current, etag=etag)
    if etag:
        resp.headers["ETag"] = etag_header(etag)
    return resp
