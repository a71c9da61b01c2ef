"""`conedata localize`: stereo frames + calibration + model -> one record per cone and method.

Per frame: rectify (when the calibration says so), find each left box's right box along the
rows (match.py), crop both views as `conedata crop` does (crop.crop_box, pad 0.1), run both
crops through the model in one batch (predict.load_model / OnnxModel.run / to_crop), turn the
keypoints into disparities (estimate.py), a position with covariance, flags and the colour
(conedata.colour, from the left crop's keypoints); and the baselines on the same boxes.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from conedata import colour, predict
from conedata.calib import StereoCamera
from conedata.crop import IMAGE_EXTS, PAD, Box, crop_box, read_yolo
from conedata.localize import baselines, estimate
from conedata.localize.estimate import Disparity, Extrinsic
from conedata.localize.match import disparity_range, match_box

METHODS = ("keypoints", "robust", "box", "sift")
MODEL_METHODS = ("keypoints", "robust")


class LocalizeError(ValueError):
    """Input localize cannot use (one line, exit 2)."""


@dataclass
class ConeRecord:
    """One cone as one method sees it, in the output frame."""

    frame: str
    id: int
    method: str
    point: np.ndarray | None
    cov: np.ndarray | None
    range: float | None
    bearing: float | None
    disparity: float | None
    sigma_disparity: float | None
    sigma_range: float | None
    color: str
    probabilities: dict[str, float]
    box_left: tuple[float, float, float, float]
    box_right: tuple[float, float, float, float] | None
    keypoints_left: list[list[float]] | None = None
    keypoints_right: list[list[float]] | None = None
    confidence: float | None = None
    flags: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.point is not None


@dataclass(frozen=True)
class FramePair:
    name: str
    left: Path
    right: Path


def pair_frames(frames: str | Path) -> list[FramePair]:
    """The frames of `frames`/left and `frames`/right paired by stem; LocalizeError on a frame
    without its other half."""
    root = Path(frames)
    sides = {}
    for side in ("left", "right"):
        d = root / side
        if not d.is_dir():
            raise LocalizeError(f"{root} has no {side}/ folder of frames")
        sides[side] = {p.stem: p for p in sorted(d.iterdir()) if p.suffix.lower() in IMAGE_EXTS}
    left, right = sides["left"], sides["right"]
    alone = sorted(set(left) ^ set(right))
    if alone:
        where = "left" if alone[0] in left else "right"
        raise LocalizeError(f"frame {alone[0]} is in {where}/ only ({len(alone)} unpaired frames)")
    if not left:
        raise LocalizeError(f"{root}/left holds no frames")
    return [FramePair(s, left[s], right[s]) for s in sorted(left)]


def frame_size(path: Path) -> tuple[int, int]:
    """(width, height) of a frame from its header; LocalizeError if it is not an image."""
    from conedata.images import image_size

    with open(path, "rb") as f:
        head = f.read(1 << 18)
    size = image_size(head) or image_size(path.read_bytes())
    if size is None:
        raise LocalizeError(f"{path} is not an image OpenCV can read")
    return size


def check_sizes(pairs: Sequence[FramePair], width: int, height: int) -> None:
    """Every frame's header against the calibration's size, before any work: LocalizeError."""
    for pair in pairs:
        for path in (pair.left, pair.right):
            if (size := frame_size(path)) != (width, height):
                raise LocalizeError(f"frame {pair.name} ({path.parent.name}) is {size[0]} x "
                                    f"{size[1]}, the calibration is for {width} x {height}")


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise LocalizeError(f"{path} is not an image OpenCV can read")
    return img


def boxes_from_yolo(path: Path, width: int, height: int) -> list[Box]:
    """A frame's YOLO boxes; none when it has no label file."""
    if not path.is_file():
        return []
    return [b for b in read_yolo(path.read_text(), width, height) if isinstance(b, Box)]


def boxes_from_truth(truth: dict) -> list[Box]:
    """The true left boxes of a truth.jsonl frame (a demo's)."""
    out = []
    for cone in truth["cones"]:
        view = cone.get("left")
        if view and view.get("box"):
            x0, y0, x1, y1 = view["box"]
            out.append(Box(x0, y0, x1, y1, cone.get("color", "unknown_cone")))
    return out


def read_truth(path: str | Path) -> dict[str, dict]:
    """truth.jsonl as {frame: record}."""
    out = {}
    try:
        for line in Path(path).read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                out[str(rec["frame"])] = rec
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise LocalizeError(f"{path}: not a truth.jsonl ({type(e).__name__}: {e})"[:300]
                            ) from None
    return out


class Localizer:
    """What stays the same over a run: the camera, the model, the methods, the frame."""

    def __init__(self, camera: StereoCamera, model: predict.OnnxModel | None,
                 methods: Sequence[str], extrinsic: Extrinsic | None = None) -> None:
        unknown = set(methods) - set(METHODS)
        if unknown:
            raise LocalizeError(f"unknown method {sorted(unknown)[0]}; one of {', '.join(METHODS)}")
        if model is None and set(methods) & set(MODEL_METHODS):
            raise LocalizeError("the keypoint methods need --model")
        if model is not None and len(model.names) != 6:
            raise LocalizeError(f"model {model.model_id} gives {len(model.names)} keypoints; "
                                "localize needs all six")
        self.camera, self.model, self.methods, self.extrinsic = camera, model, tuple(methods), extrinsic
        self.dmin, self.dmax = disparity_range(camera)

    def check_size(self, name: str, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise LocalizeError(f"frame {name} is {w} x {h}, the calibration is for "
                                f"{self.camera.width} x {self.camera.height}")

    def frame(self, name: str, left: np.ndarray, right: np.ndarray, boxes: Sequence[Box]
              ) -> list[ConeRecord]:
        """Every method's record of every box of one frame (BGR frames as read)."""
        self.check_size(name, left)
        self.check_size(name, right)
        if self.camera.maps is not None:
            left, right = self.camera.rectify(left, right)
        gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        w, h = self.camera.width, self.camera.height
        boxes = list(boxes)
        matches = [match_box(gl, gr, (b.x0, b.y0, b.x1, b.y1), self.dmin, self.dmax) for b in boxes]
        kp = self._keypoints(left, right, boxes, matches) if set(self.methods) & set(MODEL_METHODS) \
            else {}
        out = []
        for i, (b, m) in enumerate(zip(boxes, matches, strict=True)):
            box = (b.x0, b.y0, b.x1, b.y1)
            rbox = (b.x0 - m.whole, b.y0, b.x1 - m.whole, b.y1) if m else None
            col: colour.ColourEstimate | None = None
            if i in kp:
                lk, rk, lc, rc, lcrop = kp[i]
                col = colour.classify(lcrop[0], lk - lcrop[1])
            for method in self.methods:
                disp: Disparity | None = None
                conf = None
                if method in MODEL_METHODS and i in kp:
                    lk, rk, lc, rc, _ = kp[i]
                    sl = estimate.keypoint_sigma(lc, kp_scale(b, w, h, self.model))
                    sr = estimate.keypoint_sigma(rc, kp_scale(_shift(b, m.whole if m else 0), w,
                                                              h, self.model))
                    if method == "keypoints":
                        disp = estimate.paper_disparity(lk, rk, sl, sr)
                    else:
                        disp = estimate.robust_disparity(lk, rk, sl, sr,
                                                         match=m.disparity if m else None)
                    conf = float(np.nanmean(np.concatenate([lc, rc])))
                    if m is not None and abs(disp.value - m.disparity) > estimate.DISAGREE_PX \
                            and "lr_disagree" not in disp.flags:
                        disp = Disparity(disp.value, disp.sigma, disp.xy, disp.sigma_x,
                                         (*disp.flags, "lr_disagree"), disp.used)
                elif method == "box" and m is not None:
                    disp = baselines.box_disparity(box, m)
                elif method == "sift":
                    disp = baselines.sift_disparity(gl, gr, box, self.dmin, self.dmax)
                if disp is not None:
                    disp = estimate.calibrated(disp, method, self.camera)
                out.append(self._record(name, i, method, box, rbox, disp, col, conf,
                                        kp.get(i) if method in MODEL_METHODS else None))
        return out

    def _keypoints(self, left: np.ndarray, right: np.ndarray, boxes: list[Box],
                   matches: list) -> dict[int, tuple]:
        """{box index: (left kps, right kps (6, 2) frame px, left conf, right conf,
        (left crop, its origin))} for boxes whose right box was found."""
        assert self.model is not None
        w, h = self.camera.width, self.camera.height
        size = self.model.size
        images, meta = [], []
        for i, (b, m) in enumerate(zip(boxes, matches, strict=True)):
            if m is None:
                continue
            views = []
            for img, bx in ((left, b), (right, _shift(b, m.whole))):
                (x0, y0, x1, y1), _ = crop_box(bx, w, h, PAD)
                if x1 - x0 < 2 or y1 - y0 < 2:
                    break
                crop = img[y0:y1, x0:x1]
                images.append(predict.prepare_image(crop, size))
                views.append((crop, np.array([x0, y0], np.float64)))
            else:
                meta.append((i, views))
                continue
            del images[len(images) - len(views):]  # a view too small: the box is left out
        if not meta:
            return {}
        pts, conf = self.model.run(np.stack(images))
        out = {}
        for n, (i, views) in enumerate(meta):
            got = []
            for v, (crop, origin) in enumerate(views):
                ch, cw = crop.shape[:2]
                back = np.array(predict.to_crop(pts[2 * n + v], size, cw, ch)) + origin
                got.append(back)
            out[i] = (got[0], got[1], conf[2 * n], conf[2 * n + 1], views[0])
        return out

    def _record(self, name: str, i: int, method: str, box: tuple, rbox: tuple | None,
                disp: Disparity | None, col: colour.ColourEstimate | None, conf: float | None,
                kp: tuple | None) -> ConeRecord:
        color = col.color if col is not None else "unknown_cone"
        probs = col.probabilities if col is not None else {"unknown_cone": 1.0}
        pos = estimate.locate(self.camera, disp, self.extrinsic) if disp is not None else None
        flags = estimate.flags_of(disp, box, self.camera, conf) if disp is not None else ["failed"]
        if pos is not None and "border" in flags and "lr_disagree" in flags:
            # Cut by the frame's edge and the views disagree: the other view holds another
            # part of the cone (or none), so neither keypoints nor match are a depth.
            pos = None
        if disp is not None and pos is None:
            flags.append("failed")
        rec = ConeRecord(
            frame=name, id=i, method=method, point=pos.point if pos else None,
            cov=pos.cov if pos else None, range=pos.range if pos else None,
            bearing=pos.bearing if pos else None,
            disparity=disp.value if disp else None, sigma_disparity=disp.sigma if disp else None,
            sigma_range=pos.sigma_range if pos else None, color=color, probabilities=probs,
            box_left=box, box_right=rbox, confidence=conf, flags=sorted(set(flags)))
        if kp is not None:
            rec.keypoints_left = np.round(kp[0], 3).tolist()
            rec.keypoints_right = np.round(kp[1], 3).tolist()
        return rec


def _shift(b: Box, d: int) -> Box:
    return Box(b.x0 - d, b.y0, b.x1 - d, b.y1, b.color)


def kp_scale(b: Box, width: int, height: int, model: predict.OnnxModel | None) -> float:
    """Frame px per model-input px along x for the crop of box `b`."""
    (x0, _, x1, _), _ = crop_box(b, width, height, PAD)
    return (x1 - x0) / model.size if model is not None else 1.0


def localize(pairs: Sequence[FramePair], localizer: Localizer, boxes_of: BoxSource,
             progress: bool = True) -> Iterator[tuple[str, list[ConeRecord]]]:
    """(frame, records) of each frame pair, with a tqdm bar."""
    from tqdm import tqdm

    for pair in tqdm(pairs, desc="localize", unit="frame", disable=not progress):
        left, right = read_image(pair.left), read_image(pair.right)
        yield pair.name, localizer.frame(pair.name, left, right, boxes_of(pair.name))


class BoxSource:
    """The left boxes of a frame: YOLO files in a folder, or the truth's boxes."""

    def __init__(self, camera: StereoCamera, folder: Path | None = None,
                 truth: dict[str, dict] | None = None) -> None:
        self.camera, self.folder, self.truth = camera, folder, truth

    def __call__(self, frame: str) -> list[Box]:
        if self.folder is not None:
            return boxes_from_yolo(self.folder / f"{frame}.txt", self.camera.width,
                                   self.camera.height)
        if self.truth is not None:
            rec = self.truth.get(frame)
            return boxes_from_truth(rec) if rec else []
        return []
