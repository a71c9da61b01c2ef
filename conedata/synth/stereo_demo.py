"""`conedata demo --stereo`: a folder of synthetic stereo frames with everything localization needs.

    DIR/left/<frame>.jpg, DIR/right/<frame>.jpg   the rectified pair (JPEG quality 92)
    DIR/calib.conf                                the camera as a ZED calibration file
    DIR/boxes/<frame>.txt                         a detector's YOLO boxes for the left frame
    DIR/labels -> boxes                           a symlink: where `conedata crop DIR/left` looks
    DIR/truth.jsonl                               the ground truth per frame (`stereo.read_truth`)
    DIR/store/                                    the left-view crops of those boxes, cut as
                                                  `conedata crop` cuts them, with true labels

The crops are cut with conedata/crop.py's `crop_box` (pad 0.1) from the decoded left JPEG and
encoded at its quality, named `<frame>_<i>.jpg` with i the box's line in boxes/<frame>.txt, with
the `crops/<name>.json` record `conedata crop` writes: `conedata crop` on the frames and boxes gives
the same crops. Each crop's annotation is the truth mapped into the crop (augment.crop): labelled,
or rejected `not_a_cone` for a false positive, `occluded` when under 35 % of the cone is visible,
`truncated` when fewer than 3 of its keypoints are in the crop; a crop under 10 px a side (too
small to label: `validate`'s too_small) is left unlabelled.
"""

from __future__ import annotations

import contextlib
import multiprocessing
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from conedata import augment
from conedata.calib import ZED2_HD, StereoCamera, write_zed_conf
from conedata.crop import PAD, Box, crop_box, read_yolo
from conedata.images import MIN_SIDE
from conedata.labels import write
from conedata.layout import crop_info_key, image_key
from conedata.schema import NOT_IN_CROP, Annotation, CropInfo, place_not_in_crop
from conedata.storage import open_store

from .demo import DEMO_TIME, DemoError
from .stereo import ConeTruth, FrameTruth, detector_boxes, render_frame, truth_line, yolo_text

FRAME_QUALITY = 92
CROP_QUALITY = 95  # crop_frames' default
MIN_VISIBLE_SHARE = 0.35
MIN_POINTS_IN_CROP = 3


@dataclass
class StereoDemoCounts:
    """What a stereo demo wrote."""

    frames: int = 0
    cones: int = 0
    boxes: int = 0
    missed: int = 0
    false_positives: int = 0
    labeled: int = 0
    rejected: int = 0
    unlabelled: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        why = ", ".join(f"{v} {k}" for k, v in sorted(self.reasons.items()))
        return (
            f"{self.frames} stereo frames, {self.cones} cones; detector: {self.boxes} boxes, "
            f"{self.missed} cones missed, {self.false_positives} false positives; store: "
            f"{self.labeled} crops labelled, {self.rejected} rejected"
            + (f" ({why})" if why else "")
            + (
                f", {self.unlabelled} under {MIN_SIDE} px left unlabelled"
                if self.unlabelled
                else ""
            )
        )


def frame_name(seed: int, i: int) -> str:
    """`synth_`: the release tells rendered crops from real ones by their source frame."""
    return f"synth_stereo_{seed}_{i:05d}"


def _check_out(out: Path) -> None:
    if "://" in str(out) or str(out).startswith("s3:"):
        raise DemoError(f"--stereo writes a local folder, not {out}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DemoError(
            f"{out} is not empty: the stereo demo writes only into a new or empty folder"
        )


def crop_annotation(
    name: str, size: tuple[int, int], cone: ConeTruth | None, pts: np.ndarray
) -> Annotation:
    """The true annotation of a crop of `size` around `cone` (None: a false positive), with
    the cone's left-view keypoints `pts` already in crop coordinates."""
    width, height = size
    common = {
        "image": image_key(name),
        "width": width,
        "height": height,
        "labeler": "synth",
        "source": name.rsplit("_", 1)[0],
        "updated_at": DEMO_TIME,
        "revision": 1,
    }
    if cone is None:
        return Annotation.model_validate(
            {"status": "rejected", "reject_reason": "not_a_cone", **common}
        )
    view = cone.left
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= width) & (pts[:, 1] >= 0) & (pts[:, 1] <= height)
    vis = [int(v) if ok else NOT_IN_CROP for v, ok in zip(view.visibility, inside, strict=True)]
    if view.visible_share < MIN_VISIBLE_SHARE:
        reason = "occluded"
    elif sum(v != NOT_IN_CROP for v in vis) < MIN_POINTS_IN_CROP:
        reason = "truncated"
    else:
        points = place_not_in_crop(
            [(round(float(x), 3), round(float(y), 3)) for x, y in pts], vis, width, height
        )
        return Annotation.model_validate(
            {
                "status": "labeled",
                "keypoints": points,
                "visibility": vis,
                "color": cone.color,
                **common,
            }
        )
    return Annotation.model_validate({"status": "rejected", "reject_reason": reason, **common})


@dataclass(frozen=True)
class DemoFrame:
    """Everything one stereo frame adds to the demo folder, encoded (made in a worker)."""

    name: str
    left: bytes
    right: bytes
    boxes: str
    truth: FrameTruth
    crops: list[tuple[str, bytes, bytes, Annotation | None]]  # name, JPEG, crops/ record, label
    false_positives: int


def make_frame(seed: int, i: int, camera: StereoCamera = ZED2_HD) -> DemoFrame:
    """Frame i of seed `seed`: the pair, boxes, truth and crops; depends only on (seed, i)."""
    name = frame_name(seed, i)
    frame = render_frame(np.random.default_rng([seed, 29, i]), camera)
    encoded = {}
    for side, img in (("left", frame.left), ("right", frame.right)):
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, FRAME_QUALITY])
        if not ok:
            raise DemoError(f"cannot encode {side} frame {name}")
        encoded[side] = buf.tobytes()
    dets = detector_boxes(frame, np.random.default_rng([seed, 30, i]), camera)
    truth = frame.truth(name, {d.cone: k for k, d in enumerate(dets) if d.cone is not None})
    # Crops from the decoded JPEG, as `conedata crop` reads the frame.
    left = cv2.imdecode(np.frombuffer(encoded["left"], np.uint8), cv2.IMREAD_COLOR)
    if left is None:
        raise DemoError(f"cannot decode the left frame {name}")
    crops = []
    # The boxes as `conedata crop` reads them back from the YOLO text, rounding included, so
    # that it cuts these very crops from the frames.
    text = yolo_text(dets, camera)
    boxes = [b for b in read_yolo(text, camera.width, camera.height) if isinstance(b, Box)]
    for k, (det, box) in enumerate(zip(dets, boxes, strict=True)):
        rect, clipped = crop_box(box, camera.width, camera.height, PAD)
        x0, y0, x1, y1 = rect
        if x1 <= x0 or y1 <= y0:
            continue
        crop_name = f"{name}_{k}.jpg"
        cone = next((c for c in truth.cones if c.id == det.cone), None)
        kps = np.array(cone.left.keypoints if cone is not None else [(0.0, 0.0)] * 6)
        # augment.crop: the one place for coordinate maths moves the points with the crop.
        pixels, pts = augment.crop(left, kps, rect)
        ok, buf = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, CROP_QUALITY])
        if not ok:
            raise DemoError(f"cannot encode crop {crop_name}")
        info = CropInfo.model_validate(
            {
                "source": name,
                "color": det.color,
                "frame": f"{name}.jpg",
                "box": rect,
                "frame_size": (camera.width, camera.height),
                "truncated": bool(clipped) or bool(cone is not None and cone.left.truncated),
            }
        )
        # Under MIN_SIDE a side a crop is too small to label (validate's too_small): unlabelled.
        small = min(x1 - x0, y1 - y0) < MIN_SIDE
        ann = None if small else crop_annotation(crop_name, (x1 - x0, y1 - y0), cone, pts)
        crops.append((crop_name, buf.tobytes(), info.to_json(), ann))
    fps = sum(d.cone is None for d in dets)
    return DemoFrame(name, encoded["left"], encoded["right"], text, truth, crops, fps)


def _make(args: tuple[int, int, StereoCamera]) -> DemoFrame:
    return make_frame(*args)


def write_stereo_demo(
    out: str | Path,
    frames: int,
    seed: int,
    camera: StereoCamera = ZED2_HD,
    progress: bool = True,
    *,
    workers: int = 1,
) -> StereoDemoCounts:
    """Render `frames` stereo frames of seed `seed` into the new or empty folder `out`, in
    `workers` processes (the bytes are the same for any number)."""
    _check_out(Path(str(out)))
    root = Path(out)
    for sub in ("left", "right", "boxes"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    write_zed_conf(camera, root / "calib.conf", serial=seed)
    # `conedata crop DIR/left --labels yolo` looks for the boxes in DIR/labels/.
    (root / "labels").symlink_to("boxes", target_is_directory=True)
    store = open_store(str(root / "store"))
    counts = StereoDemoCounts()
    jobs = [(seed, i, camera) for i in range(frames)]
    with contextlib.ExitStack() as stack:
        made: Iterator[DemoFrame]
        if workers > 1 and frames >= 2 * workers:
            # Spawned, not forked: a fork of a process that ran OpenCV threads can hang.
            ctx = multiprocessing.get_context("spawn")
            pool = stack.enter_context(ProcessPoolExecutor(workers, mp_context=ctx))
            made = pool.map(_make, jobs)
        else:
            made = map(_make, jobs)
        truth_file = stack.enter_context(open(root / "truth.jsonl", "w", encoding="utf-8"))
        for fr in tqdm(made, total=frames, desc="stereo", unit="frame", disable=not progress):
            (root / "left" / f"{fr.name}.jpg").write_bytes(fr.left)
            (root / "right" / f"{fr.name}.jpg").write_bytes(fr.right)
            (root / "boxes" / f"{fr.name}.txt").write_text(fr.boxes)
            truth_file.write(truth_line(fr.truth) + "\n")
            counts.frames += 1
            counts.cones += len(fr.truth.cones)
            counts.boxes += fr.boxes.count("\n")
            counts.false_positives += fr.false_positives
            counts.missed += sum(
                c.left.box is not None and c.detection is None for c in fr.truth.cones
            )
            for crop_name, data, info, ann in fr.crops:
                store.put(image_key(crop_name), data, if_none_match=True)
                store.put(crop_info_key(crop_name), info, if_none_match=True)
                if ann is None:
                    counts.unlabelled += 1
                    continue
                write.create(store, crop_name, ann)
                if ann.status == "labeled":
                    counts.labeled += 1
                else:
                    counts.rejected += 1
                    reason = str(ann.reject_reason)
                    counts.reasons[reason] = counts.reasons.get(reason, 0) + 1
    return counts
