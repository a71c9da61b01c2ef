"""The store layout: every prefix of a conedata store and the key of each object in it.

A store (a folder or an S3 bucket/prefix) holds one object per crop under each prefix, named
after the crop's file name (`<name>`, e.g. `synth_00001_0.jpg`):

    cone_img/<name>              the crop image (JPEG or PNG)
    annotations/<name>.json      its label (conedata.schema.Annotation)
    crops/<name>.json            what `conedata crop` knew of it (conedata.schema.CropInfo)
    claims/<name>.json           which labeler holds it now (app state; not copied)
    returned/<name>.json         a crop a reviewer returned, to hand back first (app state)
    second-due/<name>.json       an overlap crop labelled once, awaiting its second labeling
                                 (app state)
    stats/<stem>.jsonl           time spent per crop, written in batches by the app
    index/annotations.jsonl.gz   the app's shared review snapshot (app state; not copied)
    predictions/<name>.json      a model's points for the crop
    history/<name>/<version>     every replaced label version (a second labeling's or a gold
                                 answer's under history/<name>/second/, .../gold-answers/<labeler>/)
    second/<name>.json           a second, independent labeling (for agreement)
    gold/<name>.json             a reference labeling (for labeler scores)
    gold-answers/<name>/<labeler>.json  a labeler's answer on a gold crop (never the gold label)

Every module asks this one for a prefix or a key; none spells a prefix out itself.
"""

from __future__ import annotations

from collections.abc import Callable

IMAGES = "cone_img/"
ANNOTATIONS = "annotations/"
CROPS = "crops/"
CLAIMS = "claims/"
STATS = "stats/"
INDEX = "index/"
PREDICTIONS = "predictions/"
HISTORY = "history/"
SECOND = "second/"
GOLD = "gold/"
GOLD_ANSWERS = "gold-answers/"
RETURNED = "returned/"
SECOND_DUE = "second-due/"

PREFIXES: tuple[str, ...] = (IMAGES, ANNOTATIONS, CROPS, CLAIMS, STATS, INDEX, PREDICTIONS,
                             HISTORY, SECOND, GOLD, GOLD_ANSWERS, RETURNED, SECOND_DUE)
# What a running app keeps for itself, meaningless in another store or rebuilt there from the
# annotations, so `copy` leaves it out.
APP_STATE: tuple[str, ...] = (CLAIMS, INDEX, RETURNED, SECOND_DUE)
# A store is a conedata store when it holds at least one of these.
DATA_PREFIXES: tuple[str, ...] = (IMAGES, ANNOTATIONS)

INDEX_SNAPSHOT = f"{INDEX}annotations.jsonl.gz"
# Written once the store's returned/ and second-due/ markers were made for the annotations that an
# older version wrote without them (app.tasks), so no later process reads every annotation for it.
MARKERS_DONE = f"{INDEX}markers.json"
JSON = ".json"


def crop_name(name_or_key: str) -> str:
    """The crop file name of a crop name, a `cone_img/` key or an `image` field."""
    return name_or_key.rsplit("/", 1)[-1]


def image_key(image_name: str) -> str:
    """`cone_img/<name>` for a crop file name."""
    return f"{IMAGES}{crop_name(image_name)}"


def _json_key(prefix: str, holds: str) -> Callable[[str], str]:
    """The key function `<prefix><image file name>.json` for a crop name or `cone_img/` key."""

    def key(image_name: str) -> str:
        return f"{prefix}{crop_name(image_name)}{JSON}"

    key.__doc__ = f"`{prefix}<image file name>.json`: {holds}."
    return key


annotation_key = _json_key(ANNOTATIONS, "the crop's label")
crop_info_key = _json_key(CROPS, "what `conedata crop` knows of a crop before labelling")
claim_key = _json_key(CLAIMS, "who holds the crop now")
prediction_key = _json_key(PREDICTIONS, "a model's points for the crop")
second_key = _json_key(SECOND, "a second labeling of the crop")
gold_key = _json_key(GOLD, "the reference labeling of the crop")
returned_key = _json_key(RETURNED, "a reviewer returned the crop: hand it back first")
second_due_key = _json_key(SECOND_DUE, "an overlap crop awaiting its second labeling")


def gold_answer_key(image_name: str, labeler: str) -> str:
    """`gold-answers/<image file name>/<labeler>.json`: one labeler's answer on a gold crop."""
    return f"{GOLD_ANSWERS}{crop_name(image_name)}/{labeler}{JSON}"


def history_prefix(image_name: str) -> str:
    """`history/<image file name>/`: where the replaced versions of one crop's label lie."""
    return f"{HISTORY}{crop_name(image_name)}/"


def history_key(image_name: str, revision: int, etag: str | None = None) -> str:
    """`history/<image file name>/<revision>.json`: a replaced version of the crop's annotation
    (`<revision>.<etag>.json` for a second file of one revision)."""
    tail = f"{revision}.{etag}" if etag else str(revision)
    return f"{history_prefix(image_name)}{tail}{JSON}"


def kept_labeling_key(image_name: str, record: str, revision: int, etag: str | None = None) -> str:
    """`history/<image file name>/<record>/<revision>.json`: a replaced version of a labeling kept
    apart from the annotation (`record`: `second`, or `gold-answers/<labeler>`), beside the
    annotation's own versions, which `history` lists by their bare revision numbers only;
    `<revision>.<etag>.json` for a second file of one revision."""
    tail = f"{revision}.{etag}" if etag else str(revision)
    return f"{history_prefix(image_name)}{record}/{tail}{JSON}"


def image_name(key: str) -> str:
    """The crop name of a `cone_img/<name>` key."""
    return key[len(IMAGES):] if key.startswith(IMAGES) else key


def json_name(prefix: str, key: str) -> str | None:
    """`<name>` of a `<prefix><name>.json` key directly under `prefix`; None for anything else."""
    if not key.startswith(prefix) or not key.endswith(JSON):
        return None
    name = key[len(prefix):-len(JSON)]
    return name if name and "/" not in name else None


def annotation_name(key: str) -> str | None:
    """`<name>` of an `annotations/<name>.json` key; None for anything else."""
    return json_name(ANNOTATIONS, key)
