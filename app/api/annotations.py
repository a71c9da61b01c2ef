"""A crop's annotation: GET and PUT /api/annotations/<image>, and a model's prediction of it.

The save rules are `conedata.labels.saving`'s; this view parses the request, routes gold answers and
second labelings (app.tasks), calls them and answers.
"""

from __future__ import annotations

import math
import time
from typing import Any

from flask import Blueprint, Response, abort, current_app, jsonify, request

from conedata.labels import (
    ClaimedByOther,
    Conflict,
    Precondition,
    SaveRefused,
    blind,
    save_annotation,
)
from conedata.layout import image_key, prediction_key
from conedata.roles import LABELER
from conedata.schema import SchemaError, iso, parse_prediction
from conedata.storage import NotFound, StoreError

from .. import auth, geom, get_store
from ..bodies import json_body
from ..errors import error_response, log
from . import context

bp = Blueprint("annotations", __name__)


@bp.get("/annotations/<path:image>")
@auth.login_required
def get_annotation(image: str) -> Any:
    """The crop's annotation; a labeler gets her own labeling of a gold or overlap crop instead
    (conedata.labels.blind), or a 404 as for an unlabelled crop. `?mine=1`: a reviewer's own too (the
    label page's Back: the crop she just labelled, whatever kind it was)."""
    name = context.crop_name(image)
    labeler, role = auth.logged_in()
    got = context.read_annotation(name)
    if got is None or got[0].get("labeler") != labeler:
        mine = role == LABELER or request.args.get("mine") == "1"
        if mine and (own := blind.own_labeling(get_store(), name, labeler)):
            return _uncached(own.annotation.model_dump(mode="json"), own.etag)
        if got is not None and role == LABELER and _blind(name):
            got = None  # another's labeling of a compared crop: as if there were none
    if got is None:
        abort(404, f"no annotation for {image_key(name)}")
    body, etag = got
    return _uncached(body, etag)


def _blind(name: str) -> bool:
    return blind.is_blind(get_store(), name, context.tasks().overlap)


def _conflict(name: str, message: str, labeler: str, role: str) -> Response:
    """The 412 of a save: with the version stored now, which for a labeler on a gold or overlap
    crop is her own labeling of it or nothing (never another's, nor the gold label)."""
    if role == LABELER and _blind(name):
        own = blind.own_labeling(get_store(), name, labeler)
        current = own.annotation.model_dump(mode="json") if own else None
        resp = error_response(412, message, current=current, etag=own.etag if own else None)
        if own:
            resp.headers["ETag"] = context.etag_header(own.etag)
        return resp
    return context.conflict(name, message)


@bp.get("/predictions/<path:image>")
@auth.login_required
def get_prediction(image: str) -> Any:
    """The model's pre-label for a crop (`conedata predict`), shown as a draft; 204 if none (a
    crop without one is the usual case, not an error the browser should log), 404 if the crop
    itself does not exist."""
    name = context.crop_name(image)
    try:
        data, _ = get_store().get(prediction_key(name))
    except NotFound:
        if get_store().etag(image_key(name)) is None:
            abort(404, f"no crop {image_key(name)}")
        return Response(status=204)
    try:
        pred = parse_prediction(data, prediction_key(name))
    except SchemaError as e:
        return error_response(422, str(e))
    return _uncached(pred.model_dump(mode="json"))


def _uncached(body: dict[str, Any], etag: str | None = None) -> Response:
    """The JSON of a file that may change at any time: never cached, with its ETag if it has one."""
    resp = jsonify(body)
    if etag is not None:
        resp.headers["ETag"] = context.etag_header(etag)
    resp.headers["Cache-Control"] = "no-store"
    return resp


@bp.put("/annotations/<path:image>")
@auth.login_required
def put_annotation(image: str) -> Any:
    name = context.crop_name(image)
    labeler, role = auth.logged_in()
    body = json_body()
    if not isinstance(body, dict):
        abort(400, "an annotation must be a JSON object")
    queue, tasks = context.queue(), context.tasks()
    try:
        precondition = Precondition.from_headers(request.headers.get("If-Match"),
                                                 request.headers.get("If-None-Match"))
        try:
            size = context.images().size(get_store(), name)
        except NotFound:
            abort(404, f"no crop {image_key(name)}")
        claim = queue.for_save(name, labeler)  # none if its holder's save ended it
        held_by_other = claim is not None and claim.live() and claim.labeler != labeler
        routed = None if held_by_other else tasks.route(name, body, labeler, precondition,
                                                        size)  # a gold answer, a second labeling
        if routed is None and precondition.if_match and (
                own := blind.own_labeling(get_store(), name, labeler)) is not None and \
                blind.corrects(get_store(), own, name, precondition.if_match):
            # Her correction of her own gold answer or second labeling goes there, whoever
            # holds the crop now (an If-Match of the annotation is a save of the annotation).
            routed = blind.correct(get_store(), own, name, body, labeler=labeler, size=size,
                                   if_match=precondition.if_match)
        saved = routed or save_annotation(get_store(), name, body, labeler=labeler, role=role,
                                          precondition=precondition, size=size, claim=claim,
                                          return_grace=tasks.return_grace,
                                          overlap=tasks.overlap)
    except ClaimedByOther as e:
        return error_response(e.status, e.message, claimed_by=e.extra["claimed_by"],
                              claim_expires_at=iso(e.extra["expires"]))
    except Conflict as e:
        return _conflict(name, e.message, labeler, role)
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
        queue.saved(name, mine)  # the crop's annotation is not this save: the index stays
    resp = jsonify({"annotation": ann.model_dump(mode="json"), "etag": etag,
                    "warnings": report["warnings"], "score": report["score"]})
    resp.status_code = 201 if saved.created else 200
    resp.headers["ETag"] = context.etag_header(etag)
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
    context.index().update(name, ann, etag, seconds, warnings)
    context.tasks().forget(name)
    if seconds is not None:
        current_app.extensions["stats"].record(image_key(name), ann.labeler, seconds, ann.status)
    try:
        context.queue().saved(name, claim)
    except StoreError as e:
        log.warning("saved %s but could not release its claim: %s", name, e)
