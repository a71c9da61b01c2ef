"""Review: the filtered list of annotations, accepting or returning a crop, labeler agreement
and progress."""

from __future__ import annotations

import bisect
from collections.abc import Callable
from typing import Any

from flask import Blueprint, abort, current_app, jsonify, request

from conedata.agreement import seen_by
from conedata.labels import REVIEWER_ROLES, Conflict, SaveRefused, in_overlap, review_annotation
from conedata.layout import image_key

from .. import auth, geom, get_store, returned_history
from ..bodies import json_body
from . import context

bp = Blueprint("reviewing", __name__)

MAX_LIST = 500
# returned: returned now, waiting for the labeler's fix; fixed: fixed after a return and not
# reviewed since; was_returned: returned at some time, whatever came after (app.returned_history).
REVIEW_FILTERS = ("accepted", "returned", "none", "fixed", "was_returned")
DISAGREE_PX = 3.0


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
    name = context.crop_name(image)
    by, role = auth.logged_in()
    try:
        saved = review_annotation(get_store(), name, json_body(), by=by, role=role,
                                  if_match=request.headers.get("If-Match"))
    except Conflict as e:
        return context.conflict(name, e.message)
    except SaveRefused as e:
        abort(e.status, e.message)
    ann = saved.annotation  # as the writer stored it
    w, h = (ann.width, ann.height) if ann.width and ann.height else (None, None)
    warnings = geom.report(ann.keypoints or [], ann.visibility or [], w, h, ann.color)["warnings"] \
        if ann.status == "labeled" else []
    context.index().update(name, ann, saved.etag, None, warnings)
    resp = jsonify({"annotation": ann.model_dump(mode="json"), "etag": saved.etag})
    resp.headers["ETag"] = context.etag_header(saved.etag)
    return resp


@bp.get("/annotations")
@auth.login_required
def list_annotations() -> Any:
    args = request.args
    status = args.get("status") or None
    if status not in (None, "labeled", "rejected", "invalid"):
        abort(400, "status must be labeled, rejected or invalid")
    review = args.get("review") or None
    if review not in (None, *REVIEW_FILTERS):
        abort(400, "review must be accepted, returned (now), fixed (after a return), "
                   "was_returned (ever) or none (not reviewed yet)")
    # Crops whose two labelings, or whose label and a model's prediction, are more than
    # DISAGREE_PX apart at some point (conedata.agreement).
    disagree = _flag(args.get("disagreement"), "disagreement")
    by_model = _flag(args.get("model"), "model")
    apart = raw = _agreement().disagreements()
    me, role = auth.logged_in()
    hidden = None if role in REVIEWER_ROLES else _compared(apart)
    if hidden is not None:  # a labeler: not which crops are compared, nor how far apart
        apart = {"overlap": {}, "model": apart["model"]}
    who = args.get("labeler") or None
    color = args.get("color") or None
    warned = _flag(args.get("warnings"))
    after = args.get("after") or ""
    try:
        limit = min(max(int(args.get("limit", 100)), 1), MAX_LIST)
    except ValueError:
        abort(400, "limit must be an integer")
    points = returned_history.of_app()
    legacy = points.legacy()
    records = context.index().current()  # never waits for a listing after the first
    # Paging through one query (the review page's `after`) filters the same records again: the
    # matches are kept per query while the index, the figures and the old fixes stay the same.
    key = (status, review, disagree, by_model, who, color, warned)
    cache: dict[Any, Any] = current_app.extensions.setdefault("review_lists", {})
    got = cache.get(key) if hidden is None else None
    if got is None or got[0] is not records or got[1] is not raw or got[2] is not legacy:
        matches, labelers = _matching(records, status, review, disagree, by_model, who, color,
                                      warned, hidden, me, apart, legacy)
        if hidden is None:
            if len(cache) >= 32:
                cache.clear()
            cache[key] = (records, raw, legacy, matches, labelers)
    else:
        matches, labelers = got[3], got[4]
    start = bisect.bisect_right(matches, after, key=lambda m: m[0].name) if after else 0
    page = matches[start:start + limit]
    more = page[-1][0].name if start + limit < len(matches) else None
    items = [{
        "name": rec.name,
        "image": image_key(rec.name),
        "url": f"/api/images/{image_key(rec.name)}",
        "etag": rec.etag,
        "annotation": rec.annotation.model_dump(mode="json") if rec.annotation else None,
        "error": rec.error,
        "warnings": rec.warnings,
        "disagreement_px": apart["overlap"].get(rec.name),
        "model_px": apart["model"].get(rec.name),
        "last_return": dict(last) if last else None,
    } for rec, last in page]
    points.fill(items)  # the returned points of the crops on this page, from history/
    return jsonify({"items": items, "matched": len(matches), "next": more,
                    "labelers": sorted(labelers), "has_predictions": bool(apart["model"])})


def _matching(records: list[Any], status: str | None, review: str | None,
              disagree: bool | None, by_model: bool | None, who: str | None,
              color: str | None, warned: bool | None, hidden: Callable[[str], bool] | None,
              me: str, apart: dict[str, dict[str, float]],
              legacy: Any) -> tuple[list[tuple[Any, dict[str, Any] | None]], set[str]]:
    """The records the filters keep, by name, each with its last return; every labeler seen."""
    out: list[tuple[Any, dict[str, Any] | None]] = []
    labelers: set[str] = set()
    for rec in records:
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
        if hidden is not None and (a is None or a.labeler != me) and hidden(rec.name):
            continue  # another's labeling of a gold or overlap crop (conedata.labels.blind)
        if warned is not None and bool(rec.warnings) != warned:
            continue
        last = returned_history.shown(rec.name, a, legacy)
        if review is not None and not _review_matches(review, a, last):
            continue
        if disagree is not None and (apart["overlap"].get(rec.name, 0) > DISAGREE_PX) != disagree:
            continue
        if by_model is not None and (apart["model"].get(rec.name, 0) > DISAGREE_PX) != by_model:
            continue
        out.append((rec, last))
    return out, labelers


def _review_matches(review: str, a: Any, last: dict[str, Any] | None) -> bool:
    if a is None:
        return False
    state = a.review.state if a.review else "none"
    if review == "fixed":
        return state == "none" and last is not None
    if review == "was_returned":
        return state == "returned" or last is not None
    return state == review


@bp.get("/agreement")
@auth.login_required
def get_agreement() -> Any:
    """Gold error and overlap disagreement per labeler and keypoint (conedata.agreement); a
    labeler gets her own figures only."""
    who, role = auth.logged_in()
    rep = _agreement().get()
    return jsonify(rep if role in REVIEWER_ROLES else seen_by(rep, who))


def _compared(apart: dict[str, dict[str, float]]) -> Callable[[str], bool]:
    """Whether a crop is gold or overlap, from what the process knows without a request."""
    tasks, gold_names = context.tasks(), context.tasks().gold_names()
    return lambda name: (name in gold_names or name in apart["overlap"]
                         or in_overlap(name, tasks.overlap))


def _agreement() -> Any:
    cache = current_app.extensions.get("agreement")
    if cache is None:
        from ..stats import AgreementCache

        cache = current_app.extensions["agreement"] = AgreementCache(get_store())
    return cache


@bp.get("/progress")
@auth.login_required
def progress() -> Any:
    current_app.extensions["stats"].flush()  # this process's latest timings count too
    index = context.index()
    body = index.progress(index.total_images())
    per, overall = review_counts(index.records())
    for row in body["labelers"]:
        row["review"] = per.get(row["labeler"], _no_reviews())
    body["review"] = overall
    return jsonify(body)


def _no_reviews() -> dict[str, int]:
    return {"accepted": 0, "returned": 0, "awaiting": 0}


def review_counts(records: Any) -> tuple[dict[str, dict[str, int]], dict[str, int]]:
    """Per labeler and overall: saved crops accepted, returned (waiting for the labeler's fix)
    and awaiting review (no review on the version stored: new, fixed or edited since)."""
    per: dict[str, dict[str, int]] = {}
    overall = _no_reviews()
    for rec in records:
        a = rec.annotation
        if a is None:
            continue
        state = a.review.state if a.review else "awaiting"
        row = per.setdefault(a.labeler or "(unknown)", _no_reviews())
        row[state] += 1
        overall[state] += 1
    return per, overall
