"""The stereo camera model for localization: calibration readers, rectification, projection.

Two calibration formats are read: a ZED `SN<serial>.conf` (INI sections `[LEFT_CAM_<RES>]`,
`[RIGHT_CAM_<RES>]` with `fx fy cx cy k1 k2 p1 p2 k3`, and `[STEREO]` with `Baseline` in mm,
`TY`, `TZ` in mm and the rotation vector `RX_<RES>`, `CV_<RES>`, `RZ_<RES>`), and an OpenCV stereo
file read with `cv2.FileStorage` (`K1 D1 K2 D2 R T`, raw; or `P1 P2`, already rectified). The
resolution section is chosen by the frames' size. A raw calibration with distortion, a rotation,
an off-axis translation or unequal intrinsics is rectified with `cv2.stereoRectify` (alpha 0: only
valid pixels) and `cv2.initUndistortRectifyMap`; the rectified intrinsics (P1, P2) are the model.

Frames: the optical frame of the (rectified) left camera has z forward, x right, y down; the
paper's body frame has x forward (= depth Z), y left, z up (REP-103), origin at the left camera
centre. The right camera sits `baseline` metres to the right (body y = -baseline). Pixels are
continuous with the corner origin, as annotations are: OpenCV's and ZED's pixel-centre cx, cy get
+0.5 on reading and -0.5 on writing.
"""

from __future__ import annotations

import configparser
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

ZED_SIZES: dict[str, tuple[int, int]] = {
    "2K": (2208, 1242),
    "FHD": (1920, 1080),
    "HD": (1280, 720),
    "VGA": (672, 376),
}
_ZED_DISTORTION = ("k1", "k2", "p1", "p2", "k3")


class CalibrationError(ValueError):
    """One line for the CLI (exit 2)."""


Maps = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair: both views share fx, fy, cx, cy; the right camera sits `baseline`
    metres to the right of the left one. Pixel coordinates everywhere in conedata are the
    annotations' convention: continuous, corner origin ((0,0) is the top-left corner of the
    top-left pixel). cx, cy are stored in that convention too (the readers add 0.5 to the
    OpenCV/ZED pixel-centre values)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float  # metres, > 0
    # None when the calibration has no distortion and no rotation: frames are used as they are.
    # Otherwise (left x, left y, right x, right y) for cv2.remap, from initUndistortRectifyMap.
    maps: Maps | None = field(default=None, compare=False, repr=False)

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rectified pair (the frames themselves when the calibration needs no maps)."""
        for name, img in (("left", left), ("right", right)):
            if img.shape[1] != self.width or img.shape[0] != self.height:
                raise CalibrationError(
                    f"{name} frame is {img.shape[1]}x{img.shape[0]}, the calibration is for "
                    f"{self.width}x{self.height}"
                )
        if self.maps is None:
            return left, right
        lx, ly, rx, ry = self.maps
        return (
            cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        )

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) points in the paper's body frame of the left camera (x forward = depth, y left,
        z up; metres) -> (left (N, 2), right (N, 2)) pixel positions."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = p[:, 0]
        u = self.cx - self.fx * p[:, 1] / z
        v = self.cy - self.fy * p[:, 2] / z
        left = np.stack([u, v], axis=1)
        right = np.stack([u - self.fx * self.baseline / z, v], axis=1)
        return left, right

    def project_view(self, points: np.ndarray, view: str) -> np.ndarray:
        """(N, 3) body-frame points -> (N, 2) pixels in one view ("left" or "right")."""
        left, right = self.project(points)
        return left if view == "left" else right

    def centre(self, view: str) -> np.ndarray:
        """The optical centre of one view in the left camera's body frame."""
        return np.array([0.0, 0.0 if view == "left" else -self.baseline, 0.0])

    def triangulate(self, xy_left: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        """(N, 2) left pixel positions and (N,) disparities (left x minus right x, px) -> (N, 3)
        body-frame points: x' = Z = fx·T/D, y' = −(x − cx)·Z/fx, z' = −(y − cy)·Z/fy.
        A disparity <= 0 gives NaN (the point is at or beyond infinity)."""
        xy = np.asarray(xy_left, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(disparity, dtype=np.float64).reshape(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(d > 0, self.fx * self.baseline / np.where(d > 0, d, 1.0), np.nan)
        return np.stack(
            [z, -(xy[:, 0] - self.cx) * z / self.fx, -(xy[:, 1] - self.cy) * z / self.fy], axis=1
        )

    def depth_per_px(self, depth: np.ndarray) -> np.ndarray:
        """dZ/dD = Z² / (fx·T): metres of depth per pixel of disparity error at depth Z."""
        z = np.asarray(depth, dtype=np.float64)
        return z * z / (self.fx * self.baseline)

    def scaled(self, width: int, height: int) -> StereoCamera:
        """The same distortion-free camera for frames resized to width x height."""
        sx, sy = width / self.width, height / self.height
        return StereoCamera(
            width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, self.baseline
        )


ZED2_HD = StereoCamera(1280, 720, 530.0, 530.0, 640.0, 360.0, 0.12)  # the default synthetic camera


def _check_baseline(baseline: float) -> float:
    if not np.isfinite(baseline) or abs(baseline) < 1e-6:
        raise CalibrationError(f"the stereo baseline is {abs(baseline):g} m: it must be non-zero")
    return baseline


def _from_raw(
    size: tuple[int, int],
    k1: np.ndarray,
    d1: np.ndarray,
    k2: np.ndarray,
    d2: np.ndarray,
    r: np.ndarray,
    t: np.ndarray,
) -> StereoCamera:
    """A camera from a raw stereo calibration (OpenCV's convention: x_right = R·x_left + T)."""
    t = t.reshape(3).astype(np.float64)
    _check_baseline(float(np.linalg.norm(t)))
    if t[0] >= 0:
        raise CalibrationError(
            f"T = {t.tolist()} puts the right camera left of the left one (OpenCV's T[0] is "
            "minus the baseline): left and right swapped?"
        )
    needs_maps = (
        np.any(d1 != 0)
        or np.any(d2 != 0)
        or not np.allclose(r, np.eye(3), atol=1e-12)
        or np.any(t[1:] != 0)
        or not np.allclose(k1, k2, atol=1e-12)
    )
    w, h = size
    if not needs_maps:
        return StereoCamera(
            w,
            h,
            float(k1[0, 0]),
            float(k1[1, 1]),
            float(k1[0, 2]) + 0.5,
            float(k1[1, 2]) + 0.5,
            float(-t[0]),
        )
    try:
        r1, r2, p1, p2, _q, _roi1, _roi2 = cv2.stereoRectify(
            k1, d1, k2, d2, (w, h), r, t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0
        )
        lx, ly = cv2.initUndistortRectifyMap(k1, d1, r1, p1, (w, h), cv2.CV_32FC1)
        rx, ry = cv2.initUndistortRectifyMap(k2, d2, r2, p2, (w, h), cv2.CV_32FC1)
    except cv2.error as e:
        raise CalibrationError(
            f"OpenCV cannot rectify this calibration: {str(e).strip().splitlines()[-1]}"
        ) from None
    cam = _from_projections(size, p1, p2)
    return StereoCamera(
        cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline, (lx, ly, rx, ry)
    )


def _from_projections(size: tuple[int, int], p1: np.ndarray, p2: np.ndarray) -> StereoCamera:
    """A camera from rectified projection matrices (P2[0,3] = -fx·baseline; either sign read)."""
    if p1.shape != (3, 4) or p2.shape != (3, 4):
        raise CalibrationError(f"P1 and P2 must be 3x4, got {p1.shape} and {p2.shape}")
    fx = float(p1[0, 0])
    if fx <= 0 or p1[1, 1] <= 0:
        raise CalibrationError(f"P1's focal lengths must be positive, got {fx:g}, {p1[1, 1]:g}")
    if not np.allclose(p1[:, :3], p2[:, :3], rtol=1e-6, atol=1e-6):
        raise CalibrationError("P1 and P2 differ in their intrinsics: the pair is not rectified")
    baseline = abs(_check_baseline(-float(p2[0, 3]) / float(p2[0, 0])))
    return StereoCamera(
        size[0],
        size[1],
        fx,
        float(p1[1, 1]),
        float(p1[0, 2]) + 0.5,
        float(p1[1, 2]) + 0.5,
        baseline,
    )


def _zed_section(cfg: configparser.ConfigParser, name: str) -> configparser.SectionProxy:
    for section in cfg.sections():
        if section.upper() == name:
            return cfg[section]
    raise CalibrationError(f"the calibration has no [{name}] section")


def _number(section: configparser.SectionProxy, key: str, default: float | None = None) -> float:
    raw = section.get(key)
    if raw is None:
        if default is None:
            raise CalibrationError(f"[{section.name}] has no {key}")
        return default
    try:
        value = float(raw)
    except ValueError:
        raise CalibrationError(f"[{section.name}] {key} = {raw!r} is not a number") from None
    if not np.isfinite(value):
        raise CalibrationError(f"[{section.name}] {key} = {raw!r} is not finite")
    return value


def _load_zed(text: str, size: tuple[int, int]) -> StereoCamera:
    cfg = configparser.ConfigParser(interpolation=None, strict=False)
    try:
        cfg.read_string(text)
    except configparser.Error as e:
        raise CalibrationError(f"not a ZED calibration file: {str(e).splitlines()[0]}") from None
    res = next((name for name, wh in ZED_SIZES.items() if wh == tuple(size)), None)
    if res is None:
        sizes = ", ".join(f"{n} {w}x{h}" for n, (w, h) in ZED_SIZES.items())
        raise CalibrationError(f"no ZED section fits frames of {size[0]}x{size[1]} ({sizes})")
    mats = []
    for side in ("LEFT", "RIGHT"):
        sec = _zed_section(cfg, f"{side}_CAM_{res}")
        k = np.array(
            [
                [_number(sec, "fx"), 0.0, _number(sec, "cx")],
                [0.0, _number(sec, "fy"), _number(sec, "cy")],
                [0.0, 0.0, 1.0],
            ]
        )
        d = np.array([_number(sec, key, 0.0) for key in _ZED_DISTORTION])
        mats += [k, d]
    stereo = _zed_section(cfg, "STEREO")
    baseline = _check_baseline(_number(stereo, "baseline") / 1000.0)
    ty, tz = _number(stereo, "ty", 0.0) / 1000.0, _number(stereo, "tz", 0.0) / 1000.0
    rvec = np.array([_number(stereo, f"{key}_{res.lower()}", 0.0) for key in ("rx", "cv", "rz")])
    r, _ = cv2.Rodrigues(rvec)
    # As a ZED reader in use does (rtabmap's CameraStereoZedOC): R from the rotation vector
    # (RX, CV, RZ), OpenCV's T = -(Baseline, TY, TZ) in metres (the right camera at +x).
    t = -np.array([baseline, ty, tz])
    return _from_raw(size, mats[0], mats[1], mats[2], mats[3], r, t)


def _node(fs: cv2.FileStorage, name: str) -> np.ndarray | None:
    node = fs.getNode(name)
    if node.empty() or node.isNone():
        return None
    if node.isInt() or node.isReal():
        return np.array([node.real()], dtype=np.float64)
    if node.isSeq():
        return np.array([node.at(i).real() for i in range(node.size())], dtype=np.float64)
    m = node.mat()
    return None if m is None else np.asarray(m, dtype=np.float64)


def _load_opencv(path: Path, size: tuple[int, int]) -> StereoCamera:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = fs.isOpened()
    except (cv2.error, SystemError):  # OpenCV's parser raises either on garbage
        opened = False
    if not opened:
        raise CalibrationError(f"{path.name} is neither a ZED .conf nor an OpenCV calibration file")
    try:
        mats = {name: _node(fs, name) for name in ("K1", "D1", "K2", "D2", "R", "T", "P1", "P2")}
        w_node, h_node, s_node = (_node(fs, n) for n in ("image_width", "image_height", "size"))
    except (cv2.error, SystemError) as e:
        raise CalibrationError(
            f"{path.name}: unreadable OpenCV node ({str(e).strip()[:80]})"
        ) from None
    finally:
        fs.release()
    stored: tuple[int, int] | None = None
    if w_node is not None and h_node is not None:
        stored = (int(w_node.reshape(-1)[0]), int(h_node.reshape(-1)[0]))
    elif s_node is not None and s_node.size == 2:
        stored = (int(s_node.reshape(-1)[0]), int(s_node.reshape(-1)[1]))
    if stored is not None and stored != tuple(size):
        raise CalibrationError(
            f"the calibration is for {stored[0]}x{stored[1]} frames, these are {size[0]}x{size[1]}"
        )
    raw = [mats[n] for n in ("K1", "D1", "K2", "D2", "R", "T")]
    if all(m is not None for m in raw):
        k1, d1, k2, d2, r, t = (np.asarray(m) for m in raw)
        if r.size == 3:  # a rotation vector
            r, _ = cv2.Rodrigues(r.reshape(3))
        if k1.shape != (3, 3) or k2.shape != (3, 3) or r.shape != (3, 3) or t.size != 3:
            raise CalibrationError(
                "K1, K2 and R must be 3x3 (R or a rotation vector), T must hold 3 values"
            )
        return _from_raw(size, k1, d1.reshape(-1), k2, d2.reshape(-1), r, t)
    if mats["P1"] is not None and mats["P2"] is not None:
        return _from_projections(size, np.asarray(mats["P1"]), np.asarray(mats["P2"]))
    missing = [n for n, m in zip(("K1", "D1", "K2", "D2", "R", "T"), raw, strict=True) if m is None]
    raise CalibrationError(
        f"{path.name} has neither K1 D1 K2 D2 R T (missing {' '.join(missing)}) nor P1 P2"
    )


def load_calibration(path: str | Path, size: tuple[int, int]) -> StereoCamera:
    """A ZED `SN*.conf` or an OpenCV stereo YAML (`K1 D1 K2 D2 R T`, or `P1 P2`), for frames of
    `size` = (width, height). Rectifies with cv2.stereoRectify + initUndistortRectifyMap when there
    is distortion or rotation. Raises CalibrationError (one line) on a missing section, a size no
    section fits, a zero baseline, an unreadable file."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise CalibrationError(f"cannot read calibration {p}: {e.strerror or e}") from None
    if p.suffix.lower() in (".yaml", ".yml", ".xml", ".json"):
        return _load_opencv(p, size)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise CalibrationError(f"{p.name} is not a text calibration file") from None
    first = next((line.strip() for line in text.splitlines() if line.strip()), "")
    if first.startswith("[") or p.suffix.lower() in (".conf", ".ini"):
        return _load_zed(text, size)
    return _load_opencv(p, size)


def write_zed_conf(camera: StereoCamera, path: str | Path, serial: int = 0) -> None:
    """A ZED .conf for this (distortion-free) camera, with sections for HD (and others scaled).

    The camera's own size must be a ZED size; the other resolutions are scaled from it (an
    approximation: a real ZED's 2K mode sees a wider sensor area). A rectified camera is written
    as its rectified intrinsics, which describe the rectified frames."""
    res = next((n for n, wh in ZED_SIZES.items() if wh == camera.size), None)
    if res is None:
        raise CalibrationError(f"{camera.width}x{camera.height} is not a ZED resolution")
    lines = [f"# conedata synthetic stereo camera, serial {serial}"]
    for side in ("LEFT", "RIGHT"):
        for name, (w, h) in ZED_SIZES.items():
            c = camera.scaled(w, h)
            lines += [
                f"[{side}_CAM_{name}]",
                f"fx={c.fx!r}",
                f"fy={c.fy!r}",
                f"cx={c.cx - 0.5!r}",
                f"cy={c.cy - 0.5!r}",
                *(f"{k}=0" for k in _ZED_DISTORTION),
                "",
            ]
    lines += ["[STEREO]", f"Baseline={camera.baseline * 1000.0!r}", "TY=0", "TZ=0"]
    for name in ZED_SIZES:
        lines += [f"CV_{name}=0", f"RX_{name}=0", f"RZ_{name}=0"]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
