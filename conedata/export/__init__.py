"""Release writers: native CSV/JSONL, COCO keypoints, YOLO pose, legacy, npz, Kaggle files.

Every writer streams: per-output records arrive in release order and go straight to open files
(COCO's two arrays are staged as JSON lines and joined at the end, npz arrays as raw bytes), so
memory does not grow with the number of crops. Nothing here reads the clock or the store URL:
the same records give the same bytes.

    records.py   what one crop adds: its output records, label files and image paths
    text.py      coordinates, CSV cells and JSON strings as text, written by hand
    writer.py    the aggregate files: streams, then COCO JSON, npz arrays, YOLO's data.yaml
    kaggle.py    dataset-metadata.json and the Frictionless field lists
    archive.py   the deterministic zip and sha256 of a file
"""

from .archive import ZIP_DATE, sha256_file, write_zip
from .kaggle import INPUT_COLUMNS, TOP_FILES, csv_schema, inputs_schema, kaggle_metadata
from .records import (
    FORMATS,
    ROTATION_NOTE,
    Output,
    crop_records,
    csv_columns,
    image_paths,
    keypoint_layout,
    label_files,
)
from .text import DECIMALS, json_str
from .writer import Writer

__all__ = [
    "DECIMALS", "FORMATS", "INPUT_COLUMNS", "ROTATION_NOTE", "TOP_FILES", "ZIP_DATE", "Output",
    "Writer", "crop_records", "csv_columns", "csv_schema", "image_paths", "inputs_schema",
    "json_str", "kaggle_metadata", "keypoint_layout", "label_files", "sha256_file", "write_zip",
]
