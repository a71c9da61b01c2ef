"""The demo store: synthetic crops written with a mix of ground-truth labels, rejections and
unlabelled crops, into a new or empty store only.

Every crop gets its `crops/<name>.json` (source frame, colour, whether the crop cuts the cone), as
`conedata crop` writes it: a save in the app takes the source from there, so a crop labelled
later still shares its frame's split. A synthetic crop has no camera frame, so no box.

The paper's failure cases are in it at stated rates (conedata.synth.crops): 8 % of crops cut at
an edge (`"truncated": true` in the record), 6 % with a second cone partly in the box
(`"crowded": true`, conedata.hard_cases' tag); `evaluate --store` reads both to score them
apart. The labelled cone's points stay exact; those the cut leaves outside get v = 0."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from conedata.hard_cases import CropTags
from conedata.labels import write
from conedata.labels.refusals import Conflict
from conedata.layout import crop_info_key, image_key
from conedata.schema import REJECT_REASONS, Annotation
from conedata.storage import PreconditionFailed

from .cone import CROWD_P, TRUNCATE_P
from .crops import SynthCrop, generate

LABELED_SHARE, REJECTED_SHARE = 0.5, 0.05
HARD_CASE_RATES = (f"the paper's failure cases, drawn at stated rates: {TRUNCATE_P * 100:g} % "
                   f"truncated (the cone cut at an edge, the top included), {CROWD_P * 100:g} % "
                   "crowded (a second "
                   "cone partly in the box); crops/<name>.json records which, `evaluate --store` "
                   "scores them apart")


class DemoError(ValueError):
    """A demo store that cannot be written where it was asked for (one line for the CLI)."""


class PutStore(Protocol):
    """The part of conedata.storage.Store that write_demo_store needs."""

    url: str

    def list(self, prefix: str = "", *, start_after: str | None = None) -> Iterator[str]: ...

    def put(
        self, key: str, data: bytes, *, if_match: str | None = None, if_none_match: bool = False
    ) -> str: ...


def check_empty(store: PutStore) -> None:
    """DemoError unless the store holds nothing: demo crops and labels written beside another
    store's would describe other pixels, and a user's store is never the demo's to delete."""
    first = next(iter(store.list("")), None)
    if first is not None:
        raise DemoError(f"{store.url} is not empty (it holds {first}): the demo writes only into "
                        "a new or empty store; give another --out, or delete this one first")


def crop_info(crop: SynthCrop) -> CropTags:
    """What `conedata crop` would record of a demo crop: its frame and colour (no box: a
    synthetic crop is rendered, not cut from a frame), and its hard cases."""
    return CropTags.model_validate({"source": crop.source, "color": crop.color,
                                    "truncated": crop.truncated, "crowded": crop.crowded})


def demo_annotation(
    crop: SynthCrop, kind: str, rng: np.random.Generator, now: datetime
) -> Annotation | None:
    """The annotation of a demo crop: ground truth, a rejection, or None (left unlabelled)."""
    common: dict[str, Any] = {
        "image": image_key(crop.name),
        "width": crop.width,
        "height": crop.height,
        "labeler": "synth",
        "source": crop.source,
        "updated_at": now,
        "revision": 1,
    }
    if kind == "labeled":
        points = [(round(x, 3), round(y, 3)) for x, y in crop.keypoints]
        return Annotation.model_validate(
            {"status": "labeled", "keypoints": points, "visibility": crop.visibility,
             "color": crop.color, **common})
    if kind == "rejected":
        reason = str(rng.choice([r for r in REJECT_REASONS if r != "truncated"]))
        if crop.truncated or crop.crowded:
            reason = "truncated" if crop.truncated else "multiple_cones"
        return Annotation.model_validate({"status": "rejected", "reject_reason": reason, **common})
    return None


DEMO_TIME = datetime(2026, 1, 1, tzinfo=UTC)


def _demo_kind(u: float) -> str:
    if u < REJECTED_SHARE:
        return "rejected"
    return "labeled" if u < REJECTED_SHARE + LABELED_SHARE else "unlabeled"


def write_demo_store(
    store: PutStore, count: int, seed: int, progress: bool = True, *, workers: int = 1
) -> dict[str, int]:
    """Write `count` crops, their `crops/` records and a mix of ground-truth labels, rejections
    and unlabelled crops into an empty store (DemoError otherwise). The counts name how many
    crops are truncated and crowded (drawn at 8 % and 6 %).

    Every write is a create: a store that something else fills meanwhile keeps what it got
    (counted as `kept`)."""
    check_empty(store)
    counts = {"images": 0, "labeled": 0, "rejected": 0, "unlabeled": 0, "truncated": 0,
              "crowded": 0, "kept": 0}

    def create(key: str, data: bytes) -> None:
        try:
            store.put(key, data, if_none_match=True)
        except PreconditionFailed:
            counts["kept"] += 1

    # A fixed time, not the clock: the same seed must give the same bytes.
    now = DEMO_TIME
    # Closed here even when a put fails, so the worker pool stops now, not whenever the
    # abandoned generator is collected.
    with contextlib.closing(generate(count, seed, workers=workers)) as crops:
        for i, crop in enumerate(
            tqdm(crops, total=count, disable=not progress, desc="synth", unit="crop")
        ):
            create(image_key(crop.name), crop.data)
            create(crop_info_key(crop.name), crop_info(crop).to_json())
            counts["images"] += 1
            counts["truncated"] += crop.truncated
            counts["crowded"] += crop.crowded
            rng = np.random.default_rng([seed, 3, i])
            kind = _demo_kind(rng.random())
            ann = demo_annotation(crop, kind, rng, now)
            if ann is not None:
                try:
                    write.create(store, crop.name, ann)
                except Conflict:
                    counts["kept"] += 1
            counts[kind] += 1
    return counts
