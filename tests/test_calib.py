"""The stereo camera model: both calibration formats, the bad cases, the geometry by hand."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from conedata.calib import (
    ZED2_HD,
    CalibrationError,
    StereoCamera,
    load_calibration,
    write_zed_conf,
)

# The public ZED2 fixture's HD720 figures (localization anchors), with a little distortion.
ZED2_CONF = """\
[LEFT_CAM_HD]
fx=532.0
fy=531.9
cx=637.95
cy=369.13
k1=-0.0406
k2=0.0095
p1=0.0002
p2=-0.0003
k3=-0.0047

[RIGHT_CAM_HD]
fx=534.4
fy=534.2
cx=641.3
cy=361.8
k1=-0.0411
k2=0.0102
p1=0.0001
p2=0.0002
k3=-0.0050

[LEFT_CAM_VGA]
fx=266.0
fy=265.95
cx=335.475
cy=188.565

[RIGHT_CAM_VGA]
fx=266.0
fy=265.95
cx=335.475
cy=188.565

[STEREO]
Baseline=120.058
TY=0.12
TZ=-0.31
CV_HD=0.0021
RX_HD=-0.0012
RZ_HD=0.0004
"""


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def write_yaml(path: Path, **mats: np.ndarray | int) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in mats.items():
        fs.write(k, v)
    fs.release()
    return path


def test_zed2_conf_is_rectified_with_opencv(tmp_path: Path) -> None:
    cam = load_calibration(write(tmp_path, "SN123.conf", ZED2_CONF), (1280, 720))
    assert cam.maps is not None  # distortion and rotation: maps from initUndistortRectifyMap
    assert cam.maps[0].shape == (720, 1280)
    # The rectified model is near the raw one (alpha 0 zooms in a little) and shares one fx.
    assert 500 < cam.fx < 560 and abs(cam.fx - cam.fy) < 1e-9
    assert abs(cam.baseline - 0.120058) < 2e-4
    assert abs(cam.cx - 640) < 30 and abs(cam.cy - 365) < 30


def test_zed_conf_without_distortion_uses_frames_as_they_are(tmp_path: Path) -> None:
    text = ZED2_CONF.replace("TY=0.12", "TY=0").replace("TZ=-0.31", "TZ=0")
    cam = load_calibration(write(tmp_path, "SN1.conf", text), (672, 376))
    assert cam.maps is None
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (
        266.0,
        265.95,
        335.975,
        189.065,
    )  # +0.5: corner origin
    assert cam.baseline == pytest.approx(0.120058)


def test_write_zed_conf_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "calib.conf"
    write_zed_conf(ZED2_HD, path)
    assert load_calibration(path, (1280, 720)) == ZED2_HD
    fhd = load_calibration(path, (1920, 1080))
    assert fhd.fx == pytest.approx(795.0) and fhd.cx == pytest.approx(960.0)
    assert fhd.baseline == pytest.approx(0.12)


@pytest.mark.parametrize(
    ("text", "size", "message"),
    [
        (
            ZED2_CONF.replace("[RIGHT_CAM_HD]", "[RIGHT_CAM_XX]"),
            (1280, 720),
            "no [RIGHT_CAM_HD] section",
        ),
        (ZED2_CONF, (1920, 1080), "no [LEFT_CAM_FHD] section"),
        (ZED2_CONF, (1000, 500), "no ZED section fits frames of 1000x500"),
        (ZED2_CONF.replace("Baseline=120.058", "Baseline=0"), (1280, 720), "baseline is 0 m"),
        (ZED2_CONF.replace("[STEREO]", "[OTHER]"), (1280, 720), "no [STEREO] section"),
        (ZED2_CONF.replace("fx=532.0", "fx=abc"), (1280, 720), "fx = 'abc' is not a number"),
        ("fx=1\n[[[ garbage", (1280, 720), "not a ZED calibration file"),
    ],
)
def test_bad_zed_conf_is_one_line(
    tmp_path: Path, text: str, size: tuple[int, int], message: str
) -> None:
    with pytest.raises(CalibrationError) as e:
        load_calibration(write(tmp_path, "SN9.conf", text), size)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_garbage_and_missing_files_are_one_line(tmp_path: Path) -> None:
    for path in (
        write(tmp_path, "junk.yaml", "\x00\x01 not yaml {{{"),
        write(tmp_path, "junk.txt", "hello world"),
        tmp_path / "absent.conf",
    ):
        with pytest.raises(CalibrationError) as e:
            load_calibration(path, (1280, 720))
        assert "\n" not in str(e.value)
    (tmp_path / "bin.conf").write_bytes(b"\xff\xfe\xfa" * 10)
    with pytest.raises(CalibrationError, match="not a text calibration"):
        load_calibration(tmp_path / "bin.conf", (1280, 720))


K = np.array([[530.0, 0, 639.5], [0, 530.0, 359.5], [0, 0, 1]])


def test_opencv_yaml_raw_without_distortion(tmp_path: Path) -> None:
    path = write_yaml(
        tmp_path / "stereo.yaml",
        K1=K,
        D1=np.zeros((1, 5)),
        K2=K,
        D2=np.zeros((1, 5)),
        R=np.eye(3),
        T=np.array([[-0.12], [0.0], [0.0]]),
        image_width=1280,
        image_height=720,
    )
    assert load_calibration(path, (1280, 720)) == ZED2_HD
    with pytest.raises(CalibrationError, match="for 1280x720 frames, these are 640x360"):
        load_calibration(path, (640, 360))


def test_opencv_yaml_projections(tmp_path: Path) -> None:
    p1 = np.hstack([K, np.zeros((3, 1))])
    p2 = p1.copy()
    p2[0, 3] = -530.0 * 0.12
    path = write_yaml(tmp_path / "rect.yml", P1=p1, P2=p2, size=np.array([1280, 720]))
    assert load_calibration(path, (1280, 720)) == ZED2_HD
    p2[0, 3] = 0.0
    with pytest.raises(CalibrationError, match="baseline is 0 m"):
        load_calibration(write_yaml(tmp_path / "zero.yml", P1=p1, P2=p2), (1280, 720))
    with pytest.raises(CalibrationError, match="neither K1 D1 K2 D2 R T"):
        load_calibration(write_yaml(tmp_path / "half.yml", K1=K, P1=p1), (1280, 720))


def test_hand_computed_geometry() -> None:
    cam = StereoCamera(1280, 720, 530.0, 530.0, 640.0, 360.0, 0.12)
    # A cone 10 m ahead, 1 m to the left, 0.5 m below the camera.
    left, right = cam.project(np.array([[10.0, 1.0, -0.5]]))
    assert left[0] == pytest.approx([640 - 53.0, 360 + 26.5])
    assert left[0, 0] - right[0, 0] == pytest.approx(6.36)  # D = fx·T/Z
    assert right[0, 1] == left[0, 1]  # rectified: same row
    xyz = cam.triangulate(np.array([[587.0, 386.5]]), np.array([6.36]))
    assert xyz[0] == pytest.approx([10.0, 1.0, -0.5])
    assert cam.depth_per_px(np.array([5.0, 10.0, 20.0])) == pytest.approx(
        [25 / 63.6, 100 / 63.6, 400 / 63.6]
    )  # the anchors' table: 0.39, 1.57, 6.29 m per px
    assert np.isnan(cam.triangulate(np.array([[600.0, 300.0]]), np.array([0.0]))).all()


def test_triangulate_inverts_project() -> None:
    rng = np.random.default_rng(3)
    pts = np.stack(
        [rng.uniform(2, 40, 200), rng.uniform(-15, 15, 200), rng.uniform(-2, 2, 200)], axis=1
    )
    left, right = ZED2_HD.project(pts)
    back = ZED2_HD.triangulate(left, left[:, 0] - right[:, 0])
    assert np.abs(back - pts).max() < 1e-9


def test_rectified_distorted_pair_triangulates_back(tmp_path: Path) -> None:
    k1 = np.array([[528.0, 0, 645.2], [0, 527.5, 355.1], [0, 0, 1]])
    k2 = np.array([[533.0, 0, 632.4], [0, 532.6, 364.0], [0, 0, 1]])
    d1 = np.array([-0.06, 0.03, 0.0008, -0.0006, -0.008])
    d2 = np.array([-0.055, 0.025, -0.0005, 0.0007, -0.006])
    rvec = np.array([0.003, -0.004, 0.002])
    r, _ = cv2.Rodrigues(rvec)
    t = np.array([-0.12, 0.0015, 0.001])
    path = write_yaml(tmp_path / "raw.yaml", K1=k1, D1=d1, K2=k2, D2=d2, R=r, T=t)
    cam = load_calibration(path, (1280, 720))
    assert cam.maps is not None
    r1, _r2, p1, p2, *_ = cv2.stereoRectify(
        k1, d1, k2, d2, (1280, 720), r, t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0
    )

    # A point in the raw left camera's optical frame, seen through each distorted lens.
    point = np.array([[1.4, 0.6, 7.5]])
    raw_l, _ = cv2.projectPoints(point, np.zeros(3), np.zeros(3), k1, d1)
    raw_r, _ = cv2.projectPoints(point, rvec, t, k2, d2)

    # Render a dot at each raw position, rectify the frames with the maps, find the dots.
    found = []
    frames = []
    for raw in (raw_l, raw_r):
        img = np.zeros((720, 1280), np.uint8)
        c = np.round(raw.reshape(2) * 16).astype(int)
        cv2.circle(img, (int(c[0]), int(c[1])), 6 * 16, 255, -1, cv2.LINE_AA, shift=4)
        frames.append(img)
    for img in cam.rectify(frames[0], frames[1]):
        m = cv2.moments(img.astype(np.float32))
        found.append(np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]]) + 0.5)  # corner origin
    # The same through undistortPoints with R1/P1, R2/P2 (OpenCV's pixel-centre convention).
    exact_l = cv2.undistortPoints(raw_l, k1, d1, R=r1, P=p1).reshape(2) + 0.5
    exact_r = cv2.undistortPoints(raw_r, k2, d2, R=_r2, P=p2).reshape(2) + 0.5
    assert abs(exact_l[1] - exact_r[1]) < 1e-6  # rectified: same row
    assert np.abs(found[0] - exact_l).max() < 0.15 and np.abs(found[1] - exact_r).max() < 0.15

    # Triangulated in the rectified left frame: the raw point turned by R1, in the body frame.
    truth_opt = r1 @ point[0]
    truth = np.array([truth_opt[2], -truth_opt[0], -truth_opt[1]])
    xyz = cam.triangulate(exact_l[None], np.array([exact_l[0] - exact_r[0]]))[0]
    assert np.abs(xyz - truth).max() < 1e-6
    xyz_maps = cam.triangulate(found[0][None], np.array([found[0][0] - found[1][0]]))[0]
    # 0.1 m at 7.5 m is ~0.1 px of disparity (0.88 m/px): the dots' centroids after remapping.
    assert np.abs(xyz_maps - truth).max() < 0.1


def test_rectify_checks_frame_size() -> None:
    img = np.zeros((360, 640, 3), np.uint8)
    with pytest.raises(CalibrationError, match="left frame is 640x360"):
        ZED2_HD.rectify(img, img)
    full = np.zeros((720, 1280, 3), np.uint8)
    left, right = ZED2_HD.rectify(full, full)
    assert left is full and right is full
