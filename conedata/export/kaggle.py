"""Kaggle's dataset-metadata.json: the top-level files, and the Frictionless field lists of
labels.csv and inputs.csv."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

from .records import csv_columns


def csv_schema(num_points: int, names: Sequence[str]) -> list[dict[str, str]]:
    """Frictionless field list of labels.csv, for Kaggle's dataset-metadata.json."""
    desc = {
        "id": ("string", "output image id (crop stem + rotation/variant/mirror suffix)"),
        "image": ("string", "image path relative to the split folder"),
        "split": ("string", "train, val or test"),
        "source": ("string", "camera frame the crop was cut from (the split group)"),
        "color": ("string", "FSOCO cone class"),
        "rotation": ("integer", "degrees clockwise the original crop was rotated"),
        "width": ("integer", "image width in px"),
        "height": ("integer", "image height in px"),
        "crop": ("string", "original crop file name in the store"),
        "variant": ("integer", "0 = original box, k > 0 = k-th random boundary crop"),
        "mirrored": ("boolean", "left-right mirrored (points re-indexed by flip_idx)"),
        "labeler": ("string", "who labelled the crop"),
    }
    fields = []
    for col in csv_columns(num_points):
        if col.startswith("kp"):
            k, axis = int(col[2:].split("_")[0]), col[-1]
            kind, text = "numeric", f"{names[k]} {axis} in px, continuous corner-origin coordinates"
        elif col[0] == "v" and col[1:].isdigit():
            kind, text = "integer", f"{names[int(col[1:])]} visibility: 2 visible, 1 occluded, 0 not in crop"
        else:
            kind, text = desc[col]
        fields.append({"name": col, "description": text, "type": kind})
    return fields

class Column(NamedTuple):
    """A column of a CSV file as Frictionless describes it."""

    name: str
    type: str
    description: str


# inputs.csv's columns, in order.
INPUT_FIELDS: tuple[Column, ...] = (
    Column("crop", "string", "crop file name in the store"),
    Column("group", "string", "split group: the camera frame the crop was cut from"),
    Column("bucket", "integer", "the group's split bucket, 0-99 (see manifest.json split.rule)"),
    Column("split", "string", "train, val or test"),
    Column("width", "integer", "crop width in px, as stored"),
    Column("height", "integer", "crop height in px, as stored"),
    Column("image_sha256", "string", "sha256 of the stored image"),
    Column("annotation_sha256", "string", "sha256 of the stored annotation JSON"),
)
INPUT_COLUMNS = tuple(c.name for c in INPUT_FIELDS)


def inputs_schema() -> list[dict[str, str]]:
    """Frictionless field list of inputs.csv, for Kaggle's dataset-metadata.json."""
    return [{"name": c.name, "description": c.description, "type": c.type} for c in INPUT_FIELDS]


# Kaggle's client (kaggle 2.2.5, `upload_files`) matches a resource to what it uploads by the
# top-level name only, and refuses a resource that is not a file: folders go up as archives
# (`--dir-mode zip`) that no resource can describe. So only top-level files are listed.
TOP_FILES = {
    "inputs.csv": "every crop in the release: its split group, bucket and the sha256 of its "
                  "image and annotation",
    "manifest.json": "sha256 and size of every file, the build settings, tool and library "
                     "versions",
    "validation.json": "every crop left out, with its reason",
    "README.md": "the datacard: splits, keypoint order, coordinates, formats",
    "keypoints.png": "the mean position of each keypoint, with its index and name",
}


def kaggle_metadata(*, title: str, kaggle_id: str, license_name: str, subtitle: str,
                    description: str) -> dict[str, Any]:
    """dataset-metadata.json for `kaggle datasets create -p DIR --dir-mode zip`."""
    resources: list[dict[str, Any]] = []
    for path, text in TOP_FILES.items():
        resources.append({"path": path, "description": text})
        if path == "inputs.csv":
            resources[-1]["schema"] = {"fields": inputs_schema()}
    return {
        "title": title,
        "subtitle": subtitle,
        "description": description,
        "id": kaggle_id,
        "licenses": [{"name": license_name}],
        "keywords": ["image", "computer vision", "automobiles and vehicles"],
        "resources": resources,
    }
