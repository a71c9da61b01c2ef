"""The JSON API under /api: one blueprint per concern, registered under the `api` blueprint.

    session.py      who is logged in: GET/POST/DELETE /api/session
    points.py       the keypoint template and geometry warnings for six points
    claiming.py     the next crop to label, releasing and renewing a claim
    images.py       crop bytes, cached for good
    annotations.py  reading and saving a crop's annotation, a model's prediction
    reviewing.py    the review list, accepting or returning a crop, agreement, progress
    context.py      what every view asks of the running app (crop names, queue, index, caches)
    image_cache.py  crop bytes, sizes and colour guesses kept per process
"""

from flask import Blueprint

from . import annotations, claiming, images, points, reviewing, session
from .image_cache import ImageCache

__all__ = ["ImageCache", "bp"]

bp = Blueprint("api", __name__, url_prefix="/api")
for _part in (session, points, claiming, images, annotations, reviewing):
    bp.register_blueprint(_part.bp)
