"""Claims: the next crop to label (POST /api/next), releasing and renewing a claim."""

from __future__ import annotations

import functools
from typing import Any

from flask import Blueprint, Response, abort, current_app, jsonify, request
from werkzeug.exceptions import UnprocessableEntity

from conedata.layout import image_key
from conedata.roles import ADMIN
from conedata.schema import iso
from conedata.storage import NotFound

from .. import auth, get_store, skips
from ..bodies import json_body
from ..claims import TooManyClaims
from ..errors import error_response
from . import context
from .image_cache import ImageCache

bp = Blueprint("claiming", __name__)


@bp.post("/next")
@auth.login_required
def next_crop() -> Any:
    body = json_body(required=False)
    exclude = body.get("exclude", []) if isinstance(body, dict) else []
    if not isinstance(exclude, list) or not all(isinstance(x, str) for x in exclude):
        abort(400, "exclude must be a list of image keys")
    labeler, _ = auth.logged_in()
    # What the page holds, and what this labeler skipped lately through any process.
    exclude = exclude[:100] + [image_key(n) for n in skips.recent()]
    queue = context.queue()
    images, store = context.images(), get_store()
    warm = functools.partial(_warm, current_app._get_current_object(), images, store)  # type: ignore[attr-defined]
    for _ in range(5):
        try:
            # Returned, gold and overlap crops first; every claim is within the cap.
            task = context.tasks().next(labeler, exclude)
            claim = task.claim if task else queue.next(labeler, exclude=set(exclude),
                                                       prefetch=warm)
        except TooManyClaims as e:
            return error_response(429, str(e))
        if claim is None:
            return Response(status=204)
        unreadable = None
        width: int | None
        height: int | None
        try:
            width, height = images.size(store, claim.name)
            color = context.crop_info(claim.name).color or images.color(store, claim.name)
        except NotFound:
            queue.release(claim.name, claim)  # listed, then deleted: try another
            continue
        except UnprocessableEntity as e:
            # Not an image: handed out all the same, for the page to say so and skip it (a
            # 422 here would stop the labeler's queue at this crop for good).
            width = height = color = None
            unreadable = e.description
        return jsonify({
            "color": color,
            "image": claim.image,
            "url": f"/api/images/{claim.image}",
            "width": width,
            "height": height,
            "claim_expires_at": iso(claim.expires),
            **({"unreadable": unreadable} if unreadable else {}),
            **(task.extra if task else {}),
        })
    return Response(status=204)


def _warm(app: Any, images: ImageCache, store: Any, name: str) -> None:
    """The prefetch of a claim (also run in the claim-ahead thread, hence the app context)."""
    with app.app_context():
        images.warm(store, name, color=not context.has_meta(name))


@bp.delete("/claims/<path:image>")
@auth.login_required
def release_claim(image: str) -> Any:
    name = context.crop_name(image)
    labeler, role = auth.logged_in()
    if request.args.get("skip") == "1":
        skips.remember(name)  # in the session: whichever process answers next knows it
    claim = context.queue().current(name)
    if claim is None:
        abort(404, f"no claim on {image_key(name)}")
    if claim.labeler != labeler and claim.live() and role != ADMIN:
        return error_response(409, f"{image_key(name)} is claimed by {claim.labeler}",
                              claimed_by=claim.labeler, claim_expires_at=iso(claim.expires))
    context.queue().release(name, claim, skipped=request.args.get("skip") == "1")
    return Response(status=204)


@bp.put("/claims/<path:image>")
@auth.login_required
def renew_claim(image: str) -> Any:
    name = context.crop_name(image)
    labeler, _ = auth.logged_in()
    context.images().size(get_store(), name)  # 404 for a crop that does not exist
    try:
        claim = context.queue().renew(name, labeler)  # a fresh claim is within the cap
    except TooManyClaims as e:
        return error_response(429, str(e))
    if claim is None:
        current = context.queue().current(name)
        who = current.labeler if current else None
        return error_response(409, f"{image_key(name)} is claimed by {who}", claimed_by=who)
    return jsonify({"image": claim.image, "claim_expires_at": iso(claim.expires)})
