"""The JSON API under /api: session, template, claims, images, annotations, progress."""

from __future__ import annotations

import functools
import io
import math
import threading
import time
from collections import OrderedDict
from typing import Any

from flask import Blueprint, Response, abort, current_app, jsonify, request
from PIL import Image, UnidentifiedImageError

from conedata.layout import IMAGES, annotation_key, crop_info_key, image_key, prediction_key
from conedata.review import review_annotation
from conedata.saving import (
    ClaimedByOther,
    Conflict,
    Precondition,
    SaveRefused,
    save_annotation,
)
from conedata.schema import (
    TEMPLATE,
    CropInfo,
    SchemaError,
    load_json,
    parse_annotation,
    parse_crop_info,
    parse_prediction,
)
from conedata.storage import NotFound, StoreError, check_key, md5_etag

from . import auth, geom, get_store
from .bodies import json_body
from .claims import ClaimQueue, TooManyClaims, iso
from .colors import guess_color
from .errors import error_response, log
from .index import AnnotationIndex
from .tasks import Tasks

bp = Blueprint("api", __name__, url_prefix="/api")

MIME = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png",
        ".webp": "image/webp", ".bmp": "image/bmp"}
MAX_LIST = 500


def _queue() -> ClaimQueue:
    return current_app.extensions["claims"]


def _index() -> AnnotationIndex:
    return current_app.extensions["index"]


def _name(image: str) -> str:
    """The crop file name of `cone_img/<name>` or `<name>`; 400 for anything else."""
    name = image[len(IMAGES):] if image.startswith(IMAGES) else image
    if not name or "/" in name:
        abort(400, f"invalid image {image!r}: crops live directly under {IMAGES}")
    check_key(image_key(name))  # InvalidKey -> 400
    check_key(annotation_key(name))  # the longest key made from a name (".json" added)
    return name


def _etag_header(etag: str) -> str:
    return f'"{etag}"'


# --- image bytes and sizes (crops are never rewritten, so both caches are always valid) --------


class ImageCache:
    """Crop bytes, sizes and colour guesses, kept per process (made by the app factory)."""

    def __init__(self, size: int = 512) -> None:
        self._lock = threading.Lock()
        self._bytes: OrderedDict[str, tuple[bytes, str]] = OrderedDict()
        self._sizes: dict[str, tuple[int, int]] = {}
        self._colors: dict[str, str | None] = {}
        self._max = size

    def get(self, store: Any, name: str) -> tuple[bytes, str]:
        key = image_key(name)
        with self._lock:
            hit = self._bytes.get(key)
            if hit is not None:
                self._bytes.move_to_end(key)
                return hit
        # The bytes only; the ETag is the MD5 S3 would give, the same in every process.
        data = store.read(key)
        etag = md5_etag(data)
        with self._lock:
            self._bytes[key] = (data, etag)
            if len(self._bytes) > self._max:
                self._bytes.popitem(last=False)
        return data, etag

    def size(self, store: Any, name: str) -> tuple[int, int]:
        with self._lock:
            got = self._sizes.get(name)
        if got is not None:
            return got
        data, _ = self.get(store, name)
        try:
            with Image.open(io.BytesIO(data)) as im:  # reads the header, not the pixels
                got = (int(im.width), int(im.height))
        except (UnidentifiedImageError, OSError):
            abort(422, f"{image_key(name)} is not an image the server can read")
        with self._lock:
            if len(self._sizes) > 500_000:
                self._sizes.clear()
            self._sizes[name] = got
        return got


    def color(self, store: Any, name: str) -> str | None:
        """`guess_color` of the crop's pixels, worked out once per process."""
        with self._lock:
            if name in self._colors:
                return self._colors[name]
        got = guess_color(self.get(store, name)[0], self.size(store, name))
        with self._lock:
            if len(self._colors) > 500_000:
                self._colors.clear()
            self._colors[name] = got
        return got

    def warm(self, store: Any, name: str) -> None:
        """Read what `POST /api/next` answers with (size, colour), so it is ready in memory."""
        self.size(store, name)
        if not _has_meta(name):
            self.color(store, name)


def _images() -> ImageCache:
    return current_app.extensions["image_cache"]


# --- session ---------------------------------------------------------------------------------


def _session_body() -> dict[str, Any]:
    name, role = auth.current_user()
    return {"labeler": name, "role": role, "csrf_token": auth.csrf_token(),
            "auth": not current_app.config["NO_AUTH"]}


@bp.get("/session")
def get_session() -> Any:
    return jsonify(_session_body())


@bp.post("/session")
def post_session() -> Any:
    """No-auth: `{"labeler": NAME}` sets the name. Otherwise `{"labeler", "password"}` logs in."""
    body = json_body()
    if not isinstance(body, dict):
        abort(400, "send a JSON object")
    name = body.get("labeler")
    if not isinstance(name, str) or not auth.valid_name(name):
        abort(400, "labeler must be 1-40 letters, digits, '_', '.', '-' or spaces")
    if current_app.config["NO_AUTH"]:
        auth.log_in(name, "reviewer")
    else:
        try:
            role = auth.check_login(name, body.get("password"))
        except auth.LoginRefused as e:
            abort(401, str(e))
        auth.log_in(name, role)  # Throttled: 429 (errors.py)
    return jsonify(_session_body())


@bp.delete("/session")
def delete_session() -> Any:
    auth.log_out()
    return jsonify(_session_body())


@bp.get("/template")
def template() -> Any:
    body = TEMPLATE.model_dump(mode="json")
    body["swap_code"] = geom.SWAP_CODE
    return jsonify(body)


# --- claims -----------------------------------------------------------------------------------


@bp.post("/next")
@auth.login_required
def next_crop() -> Any:
    body = json_body(required=False)
    exclude = body.get("exclude", []) if isinstance(body, dict) else []
    if not isinstance(exclude, list) or not all(isinstance(x, str) for x in exclude):
        abort(400, "exclude must be a list of image keys")
    labeler, _ = auth.logged_in()
    queue = _queue()
    images, store = _images(), get_store()
    warm = functools.partial(_warm, current_app._get_current_object(), images, store)  # type: ignore[attr-defined]
    for _ in range(5):
        task = _tasks().next(labeler, exclude[:100])  # returned, gold and overlap crops first
        try:
            claim = task.claim if task else queue.next(labeler, exclude=set(exclude[:100]),
                                                       prefetch=warm)
        except TooManyClaims as e:
            return error_response(429, str(e))
        if claim is None:
            return Response(status=204)
        try:
            width, height = images.size(store, claim.name)
            color = _crop_info(claim.name).color or images.color(store, claim.name)
        except NotFound:
            queue.release(claim.name, claim)  # listed, then deleted: try another
            continue
        return jsonify({
            "color": color,
            "image": claim.image,
            "url": f"/api/images/{claim.image}",
            "width": width,
            "height": height,
            "claim_expires_at": iso(claim.expires),
            **(task.extra if task else {}),
        })
    return Response(status=204)


def _tasks() -> Tasks:
    return current_app.extensions["tasks"]


def _warm(app: Any, images: ImageCache, store: Any, name: str) -> None:
    """The prefetch of a claim (also run in the claim-ahead thread, hence the app context)."""
    with app.app_context():
        images.warm(store, name)


def _has_meta(name: str) -> bool:
    return _queue().has_meta(name)


def _crop_info(name: str) -> CropInfo:
    """The record `conedata crop` left in `crops/<name>.json` (frame, colour); empty if none."""
    if not _has_meta(name):
        return CropInfo()
    try:
        data, _ = get_store().get(crop_info_key(name))
    except NotFound:
        return CropInfo()
    return parse_crop_info(data) or CropInfo()


@bp.delete("/claims/<path:image>")
@auth.login_required
def release_claim(image: str) -> Any:
    name = _name(image)
    labeler, role = auth.logged_in()
    claim = _queue().current(name)
    if claim is None:
        abort(404, f"no claim on {image_key(name)}")
    if claim.labeler != labeler and claim.live() and role != "admin":
        return error_response(409, f"{image_key(name)} is claimed by {claim.labeler}",
                              claimed_by=claim.labeler, claim_expires_at=iso(claim.expires))
    _queue().release(name, claim, skipped=request.args.get("skip") == "1")
    return Response(status=204)


@bp.put("/claims/<path:image>")
@auth.login_required
def renew_claim(image: str) -> Any:
    name = _name(image)
    labeler, _ = auth.logged_in()
    _images().size(get_store(), name)  # 404 for a crop that does not exist
    claim = _queue().renew(name, labeler)
    if claim is None:
        current = _queue().current(name)
        who = current.labeler if current else None
        return error_response(409, f"{image_key(name)} is claimed by {who}", claimed_by=who)
    return jsonify({"image": claim.image, "claim_expires_at": iso(claim.expires)})


# --- images -----------------------------------------------------------------------------------


@bp.get("/images/<path:key>")
@auth.login_required
def get_image(key: str) -> Any:
    name = _name(key)
    suffix = "." + name.rsplit(".", 1)[-1].lower() if "." in name else ""
    if suffix not in MIME:
        abort(404, f"{key} is not a crop")
    data, etag = _images().get(get_store(), name)
    resp = Response(data, mimetype=MIME[suffix])
    resp.set_etag(etag)
    # Crops are never rewritten: cache them for good (private: the API needs a session).
    resp.headers["Cache-Control"] = "private, max-age=31536000, immutable"
    resp.headers["X-Content-Type-Options"] = "nosniff"
    return resp.make_conditional(request)


# --- annotations ------------------------------------------------------------------------------


def _read_annotation(name: str) -> tuple[dict[str, Any], str] | None:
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


@bp.get("/annotations/<path:image>")
@auth.login_required
def get_annotation(image: str) -> Any:
    name = _name(image)
    got = _read_annotation(name)
    if got is None:
        abort(404, f"no annotation for {image_key(name)}")
    body, etag = got
    resp = jsonify(body)
    resp.headers["ETag"] = _etag_header(etag)
    resp.headers["Cache-Control"] = "no-store"
    return resp


@bp.get("/predictions/<path:image>")
@auth.login_required
def get_prediction(image: str) -> Any:
    """The model's pre-label for a crop (`conedata predict`), shown as a draft; 404 if none."""
    name = _name(image)
    try:
        data, _ = get_store().get(prediction_key(name))
    except NotFound:
        abort(404, f"no prediction for {image_key(name)}")
    try:
        pred = parse_prediction(data, prediction_key(name))
    except SchemaError as e:
        return error_response(422, str(e))
    resp = jsonify(pred.model_dump(mode="json"))
    resp.headers["Cache-Control"] = "no-store"
    return resp


def _conflict(name: str, message: str) -> Response:
    got = _read_annotation(name)
    current, etag = got if got else (None, None)
    resp = error_response(412, message, current=current, etag=etag)
    if etag:
        resp.headers["ETag"] = _etag_header(etag)
    return resp


@bp.put("/annotations/<path:image>")
@auth.login_required
def put_annotation(image: str) -> Any:
    name = _name(image)
    labeler, role = auth.logged_in()
    body = json_body()
    if not isinstance(body, dict):
        abort(400, "an annotation must be a JSON object")
    try:
        precondition = Precondition.from_headers(request.headers.get("If-Match"),
                                                 request.headers.get("If-None-Match"))
        try:
            size = _images().size(get_store(), name)
        except NotFound:
            abort(404, f"no crop {image_key(name)}")
        claim = _queue().held(name, labeler) or _queue().current(name)
        held_by_other = claim is not None and claim.live() and claim.labeler != labeler
        routed = None if held_by_other else _tasks().route(name, body, labeler, precondition,
                                                           size)  # a gold answer, a second labeling
        saved = routed or save_annotation(get_store(), name, body, labeler=labeler, role=role,
                                          precondition=precondition, size=size, claim=claim,
                                          source=lambda: _crop_info(name).source)
    except ClaimedByOther as e:
        return error_response(e.status, e.message, claimed_by=e.extra["claimed_by"],
                              claim_expires_at=iso(e.extra["expires"]))
    except Conflict as e:
        return _conflict(name, e.message)
    except SaveRefused as e:
        abort(e.status, e.message)
    ann, etag = saved.annotation, saved.etag
    width, height = size
    report = geom.report(ann.keypoints or [], ann.visibility or [], width, height, ann.color) \
        if ann.status == "labeled" else {"warnings": [], "score": None, "swap": False}
    mine = claim if claim is not None and claim.labeler == labeler else None
    seconds = _seconds(mine)
    if routed is None:
        _after_save(name, ann, etag, mine, seconds, report["warnings"])
    elif mine is not None:
        _queue().saved(name, mine)  # the crop's annotation is not this save: the index stays
    resp = jsonify({"annotation": ann.model_dump(mode="json"), "etag": etag,
                    "warnings": report["warnings"], "score": report["score"]})
    resp.status_code = 201 if saved.created else 200
    resp.headers["ETag"] = _etag_header(etag)
    return resp


def _seconds(claim: Any) -> float | None:
    """Time spent on the crop: the page's own measure, else since the claim was made."""
    sent = request.headers.get("X-Labeling-Seconds")
    if sent:
        try:
            value = float(sent)
        except ValueError:
            value = math.nan
        if math.isfinite(value) and 0 <= value <= 3600:
            return round(value, 3)
    if claim is not None:
        return round(max(time.time() - claim.claimed_at, 0.0), 3)
    return None


def _after_save(name: str, ann: Any, etag: str, claim: Any, seconds: float | None,
                warnings: list[dict[str, Any]]) -> None:
    """Release the claim and record the time; the save already stands if these fail."""
    _index().update(name, ann, etag, seconds, warnings)
    _tasks().forget(name)
    if seconds is not None:
        current_app.extensions["stats"].record(image_key(name), ann.labeler, seconds, ann.status)
    try:
        _queue().saved(name, claim)
    except StoreError as e:
        log.warning("saved %s but could not release its claim: %s", name, e)


def _flag(value: str | None, name: str = "warnings") -> bool | None:
    if value in (None, ""):
        return None
    if value.lower() in ("1", "true", "yes"):
        return True
    if value.lower() in ("0", "false", "no"):
        return False
    abort(400, f"{name} must be 1 or 0, not {value!r}")


@bp.post("/reviews/<path:image>")
@auth.login_required
def post_review(image: str) -> Any:
    """Accept or return a crop: `{"state", "note"}` with `If-Match: <the annotation's ETag>`."""
    name = _name(image)
    by, role = auth.logged_in()
    try:
        saved = review_annotation(get_store(), name, json_body(), by=by, role=role,
                                  if_match=request.headers.get("If-Match"))
    except Conflict as e:
        return _conflict(name, e.message)
    except SaveRefused as e:
        abort(e.status, e.message)
    ann = saved.annotation
    w, h = (ann.width, ann.height) if ann.width and ann.height else (None, None)
    warnings = geom.report(ann.keypoints or [], ann.visibility or [], w, h, ann.color)["warnings"] \
        if ann.status == "labeled" else []
    _index().update(name, ann, saved.etag, None, warnings)
    resp = jsonify({"annotation": ann.model_dump(mode="json"), "etag": saved.etag})
    resp.headers["ETag"] = _etag_header(saved.etag)
    return resp


REVIEW_FILTERS = ("accepted", "returned", "none")
DISAGREE_PX = 3.0


@bp.get("/annotations")
@auth.login_required
def list_annotations() -> Any:
    args = request.args
    status = args.get("status") or None
    if status not in (None, "labeled", "rejected", "invalid"):
        abort(400, "status must be labeled, rejected or invalid")
    review = args.get("review") or None
    if review not in (None, *REVIEW_FILTERS):
        abort(400, "review must be accepted, returned or none (not reviewed yet)")
    # Crops whose two labelings, or whose label and a model's prediction, are more than
    # DISAGREE_PX apart at some point (conedata.agreement).
    disagree = _flag(args.get("disagreement"), "disagreement")
    by_model = _flag(args.get("model"), "model")
    apart = _agreement().disagreements()
    who = args.get("labeler") or None
    color = args.get("color") or None
    warned = _flag(args.get("warnings"))
    after = args.get("after") or ""
    try:
        limit = min(max(int(args.get("limit", 100)), 1), MAX_LIST)
    except ValueError:
        abort(400, "limit must be an integer")
    items: list[dict[str, Any]] = []
    matched = 0
    labelers: set[str] = set()
    more = None
    for rec in _index().records():
        a = rec.annotation
        if a is not None and a.labeler:
            labelers.add(a.labeler)
        if status == "invalid":
            if a is not None:
                continue
        elif a is None or (status and a.status != status):
            continue
        if a is not None and ((who and a.labeler != who) or (color and a.color != color)):
            continue
        if warned is not None and bool(rec.warnings) != warned:
            continue
        if review is not None and (a is None or (a.review.state if a.review else "none") != review):
            continue
        if disagree is not None and (apart["overlap"].get(rec.name, 0) > DISAGREE_PX) != disagree:
            continue
        if by_model is not None and (apart["model"].get(rec.name, 0) > DISAGREE_PX) != by_model:
            continue
        matched += 1
        if rec.name <= after:
            continue
        if len(items) >= limit:
            more = more or items[-1]["name"]
            continue
        items.append({
            "name": rec.name,
            "image": image_key(rec.name),
            "url": f"/api/images/{image_key(rec.name)}",
            "etag": rec.etag,
            "annotation": a.model_dump(mode="json") if a is not None else None,
            "error": rec.error,
            "warnings": rec.warnings,
            "disagreement_px": apart["overlap"].get(rec.name),
            "model_px": apart["model"].get(rec.name),
        })
    return jsonify({"items": items, "matched": matched, "next": more,
                    "labelers": sorted(labelers), "has_predictions": bool(apart["model"])})


@bp.get("/agreement")
@auth.login_required
def get_agreement() -> Any:
    """Gold error and overlap disagreement per labeler and keypoint (conedata.agreement)."""
    return jsonify(_agreement().get())


def _agreement() -> Any:
    cache = current_app.extensions.get("agreement")
    if cache is None:
        from .stats import AgreementCache

        cache = current_app.extensions["agreement"] = AgreementCache(get_store())
    return cache


@bp.get("/progress")
@auth.login_required
def progress() -> Any:
    current_app.extensions["stats"].flush()  # this process's latest timings count too
    total = _index().total_images()
    return jsonify(_index().progress(total))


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
