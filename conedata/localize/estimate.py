"""From a disparity to a 3D cone: the paper's estimate, the robust one, the covariance, flags.

Frames: the camera's body frame of conedata.calib (origin at the left camera, x forward = depth,
y left, z up; metres), moved into the vehicle frame by an optional `Extrinsic`. Pixels are
full-frame, continuous, corner origin (the annotations' convention).

The error model: every coordinate of the triangulated point scales with Z = fx·T / D, so the
point's derivative along the disparity is dp/dD = −p / D (|dZ/dD| = Z² / (fx·T)), and along
the image column it is dy'/dx = −Z / fx. The covariance is J·diag(σ_D², σ_x²)·Jᵀ with σ_D from the
keypoints (their confidences, and how much the six per-point disparities agree) and σ_x the
column error of the mean left point, plus a floor of SIGMA_FLOOR_M on each axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from conedata.calib import StereoCamera

# Per-keypoint error model, in pixels of the model's S x S input: σ = a·exp(b·(1 − confidence)),
# fitted to the default model's x errors on 20 rendered frames (259 cones; median |error| 0.32
# px at confidence 0.9-1, 0.74 at 0.6-0.8, 1.4 at 0.2-0.4, 5 below 0.2); SIGMA_FIT then
# calibrates each method's σ_D (bench/bench_localize.py).
KP_SIGMA_A, KP_SIGMA_B = 0.385, 4.0
# The patch match's sub-pixel disparity (match.py): median |error| 0.04 px on the same frames
# against the axis's disparity (it sees the cone's near surface, ~0.1 m in front of the axis).
MATCH_SIGMA = 0.06
GATE = 3.0  # the keypoints and the patch match fuse only within this many σ of each other
# The last step of each method's σ_D: × c·(Z / 10 m)^g, fitted (least squares on log k68 over
# the 0-20 m bins) so that 68 % of range errors fall within 1σ: the default model trained by
# bench/bench_localize.py (demo --stereo seed 2) on 20 frames of seed 1; the bench checks it on
# seed 3's. The model's left and right errors are correlated (0.34: the two crops are nearly
# the same picture), so the six-point σ of independent errors overstates σ_D near (big crops)
# and the patch match's constant σ understates it far: measured, not assumed.
SIGMA_FIT = {"keypoints": (0.166, 1.249), "robust": (1.256, 0.37), "box": (0.687, -0.09),
             "sift": (0.879, -0.156)}
MIN_SIGMA_D = 0.02  # px: rendering, JPEG and rectification leave at least this much
OUTLIER_K = 3.0  # a keypoint disparity further than this many robust σ from the median is out
MIN_DISPARITY = 1.0  # px: below it a cone is beyond ~60 m for the ZED2, and Z is noise
LOW_CONFIDENCE = 0.5
DISAGREE_PX = 3.0  # left/right rows or keypoint disparities this far apart: the views disagree
BORDER_PX = 2.0
# m: a floor under every σ, for what no disparity error describes (the render, the cone's
# surface against its axis); without it the nearest cones' 1σ held 45-63 % of their errors.
SIGMA_FLOOR_M = 0.008


@dataclass(frozen=True)
class Extrinsic:
    """The left camera's pose in the vehicle frame: p_vehicle = rotation @ p_camera + translation."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_pose(cls, x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0,
                  yaw: float = 0.0) -> Extrinsic:
        """From a position (m) and roll, pitch, yaw (degrees, about x, y, z; applied z·y·x)."""
        r, p, w = np.radians([roll, pitch, yaw])
        rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
        ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
        rz = np.array([[np.cos(w), -np.sin(w), 0], [np.sin(w), np.cos(w), 0], [0, 0, 1]])
        return cls(rz @ ry @ rx, np.array([x, y, z], np.float64))

    @classmethod
    def parse(cls, text: str) -> Extrinsic:
        """`x,y,z[,roll,pitch,yaw]` (metres, degrees); ValueError with one line otherwise."""
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) not in (3, 6):
            raise ValueError(f"--extrinsic is x,y,z[,roll,pitch,yaw] (m, degrees), got {text!r}")
        return cls.from_pose(*values)

    def apply(self, point: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.rotation @ point + self.translation, self.rotation @ cov @ self.rotation.T


@dataclass(frozen=True)
class Disparity:
    """A disparity (px), its σ (px), the left image point it belongs to, and what was seen."""

    value: float
    sigma: float
    xy: tuple[float, float]
    sigma_x: float = 0.5
    flags: tuple[str, ...] = ()
    used: int = 6  # keypoints (or matches) that went into it


def keypoint_sigma(confidence: np.ndarray, scale: np.ndarray | float) -> np.ndarray:
    """Per-keypoint σ in full-frame px: the error model in input px, times the crop's scale
    (crop px per input px)."""
    conf = np.clip(np.nan_to_num(np.asarray(confidence, np.float64), nan=0.5), 0, 1)
    return KP_SIGMA_A * np.exp(KP_SIGMA_B * (1 - conf)) * np.asarray(scale, np.float64)


def paper_disparity(left: np.ndarray, right: np.ndarray, sigma_l: np.ndarray,
                    sigma_r: np.ndarray, visible: np.ndarray | None = None) -> Disparity:
    """The paper's estimate: D = mean x of the (visible) left keypoints minus that of the right;
    σ_D of a mean of independent errors, grown by how much the six disparities disagree."""
    vis = np.ones(len(left), bool) if visible is None else np.asarray(visible, bool)
    if not vis.any():
        vis = np.ones(len(left), bool)
    n = int(vis.sum())
    d = left[vis, 0] - right[vis, 0]
    value = float(d.mean())
    model = float(np.sqrt(np.sum(sigma_l[vis] ** 2 + sigma_r[vis] ** 2)) / n)
    spread = float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0
    sigma = _combine(model, spread)
    xy = left[vis].mean(axis=0)
    sx = float(np.sqrt(np.sum(sigma_l[vis] ** 2)) / n)
    return Disparity(value, sigma, (float(xy[0]), float(xy[1])), sx,
                     _disagree(left[vis], right[vis], d), n)


def robust_disparity(left: np.ndarray, right: np.ndarray, sigma_l: np.ndarray,
                     sigma_r: np.ndarray, visible: np.ndarray | None = None,
                     match: float | None = None) -> Disparity:
    """Per-keypoint disparities weighted by 1/σ² (σ from the confidences of both views), a
    keypoint whose disparity or row disagreement is an outlier against the others left out;
    then fused (inverse variance) with the patch match's sub-pixel disparity `match` when the
    two agree within GATE σ: the keypoints gate the match (a patch that locked onto an occluder
    or the ground is left out and flagged), the match sharpens the keypoints."""
    vis = np.ones(len(left), bool) if visible is None else np.asarray(visible, bool)
    if not vis.any():
        vis = np.ones(len(left), bool)
    d = left[:, 0] - right[:, 0]
    var = sigma_l ** 2 + sigma_r ** 2
    keep = vis.copy()
    med = float(np.median(d[keep]))
    # A robust σ: the larger of the model's and the points' own spread (MAD), so a tight set
    # of points does not reject a point for a fraction of a pixel.
    mad = 1.4826 * float(np.median(np.abs(d[keep] - med)))
    scale = np.sqrt(var + mad ** 2)
    keep &= np.abs(d - med) <= OUTLIER_K * scale
    keep &= np.abs(left[:, 1] - right[:, 1]) <= OUTLIER_K * np.sqrt(var) + DISAGREE_PX
    if keep.sum() < 2:
        keep = vis.copy()
    w = 1 / var[keep]
    value = float(np.sum(w * d[keep]) / w.sum())
    model = float(np.sqrt(1 / w.sum()))
    n = int(keep.sum())
    resid = d[keep] - value
    spread = float(np.sqrt(np.sum(w * resid ** 2) / w.sum() / max(n - 1, 1)))
    # The point is the plain mean of the kept left points: symmetric about the cone's axis
    # (weights would pull it to one side and cost lateral accuracy).
    xy = left[keep].mean(axis=0)
    flags = _disagree(left[vis], right[vis], d[vis])
    if keep.sum() < vis.sum() - 1:
        flags = (*flags, "outliers")
    sigma = float(np.hypot(model, spread))
    if match is not None and np.isfinite(match):
        if abs(match - value) <= GATE * float(np.hypot(sigma, MATCH_SIGMA)):
            w_kp, w_m = 1 / sigma ** 2, 1 / MATCH_SIGMA ** 2
            value = (value * w_kp + match * w_m) / (w_kp + w_m)
            sigma = float(np.sqrt(1 / (w_kp + w_m)))
        else:
            # They disagree: keep the keypoints (unless their D is no depth at all), and let σ
            # cover both, so the covariance says what is known.
            if value < MIN_DISPARITY / 2:
                value = match
            sigma = float(np.hypot(sigma, match - value))
            if "lr_disagree" not in flags:
                flags = (*flags, "lr_disagree")
    sx = float(np.sqrt(np.sum(sigma_l[keep] ** 2)) / n)
    return Disparity(value, max(MIN_SIGMA_D, sigma), (float(xy[0]), float(xy[1])), sx, flags, n)


def calibrated(disp: Disparity, method: str, camera: StereoCamera) -> Disparity:
    """`disp` with its σ_D scaled by the method's SIGMA_FIT at its depth."""
    c, g = SIGMA_FIT.get(method, (1.0, 0.0))
    if disp.value <= 0:
        return disp
    z = camera.fx * camera.baseline / disp.value
    sigma = max(MIN_SIGMA_D / 4, disp.sigma * c * (z / 10.0) ** g)
    return Disparity(disp.value, sigma, disp.xy, disp.sigma_x, disp.flags, disp.used)


def _combine(model: float, spread: float) -> float:
    return max(MIN_SIGMA_D, float(np.hypot(model, spread)))


def _disagree(left: np.ndarray, right: np.ndarray, d: np.ndarray) -> tuple[str, ...]:
    """("lr_disagree",) when the views' rows differ (rectified frames share rows) or the
    keypoints' disparities spread more than DISAGREE_PX."""
    rows = float(np.median(np.abs(left[:, 1] - right[:, 1]))) if len(left) else 0.0
    spread = float(d.max() - d.min()) if len(d) else 0.0
    return ("lr_disagree",) if rows > DISAGREE_PX or spread > 2 * DISAGREE_PX else ()


@dataclass(frozen=True)
class Position:
    """A cone's position in the output frame, its covariance, range and bearing."""

    point: np.ndarray  # (3,)
    cov: np.ndarray  # (3, 3)
    range: float
    bearing: float  # radians, positive to the left (y)

    @property
    def ground_cov(self) -> np.ndarray:
        """The 2x2 ground-plane block (x, y) that trackers take."""
        return self.cov[:2, :2]

    @property
    def sigma_range(self) -> float:
        """σ along the line of sight on the ground."""
        u = self.point[:2] / max(float(np.linalg.norm(self.point[:2])), 1e-9)
        return float(np.sqrt(max(u @ self.ground_cov @ u, 0.0)))


def locate(camera: StereoCamera, disp: Disparity, extrinsic: Extrinsic | None = None
           ) -> Position | None:
    """The triangulated point (StereoCamera.triangulate) with its covariance; None when the
    disparity is below half MIN_DISPARITY (beyond ~120 m on the ZED2: no depth at all)."""
    if not np.isfinite(disp.value) or disp.value < MIN_DISPARITY / 2:
        return None
    p = camera.triangulate(np.array([disp.xy], np.float64), np.array([disp.value]))[0]
    j_d = -p / disp.value  # every coordinate scales with 1 / D
    j_x = np.array([0.0, -p[0] / camera.fx, 0.0])
    cov = (np.outer(j_d, j_d) * disp.sigma ** 2 + np.outer(j_x, j_x) * disp.sigma_x ** 2
           + np.eye(3) * SIGMA_FLOOR_M ** 2)
    if extrinsic is not None:
        p, cov = extrinsic.apply(p, cov)
    return Position(p, cov, float(np.hypot(p[0], p[1])), float(np.arctan2(p[1], p[0])))


def flags_of(disp: Disparity, box: tuple[float, float, float, float], camera: StereoCamera,
             confidence: float | None) -> list[str]:
    """The named doubts of an estimate: border, min_disparity, lr_disagree, low_confidence."""
    flags = list(disp.flags)
    x0, y0, x1, y1 = box
    if x0 <= BORDER_PX or y0 <= BORDER_PX or x1 >= camera.width - BORDER_PX or \
            y1 >= camera.height - BORDER_PX:
        flags.append("border")
    if disp.value < MIN_DISPARITY:
        flags.append("min_disparity")
    if confidence is not None and confidence < LOW_CONFIDENCE:
        flags.append("low_confidence")
    return flags
