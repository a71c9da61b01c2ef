"""The stereo renderer: exact per-view keypoints, real occlusion and borders, the truth file, and
`conedata demo --stereo` feeding `conedata build` (issue 29)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from conedata.calib import ZED2_HD, load_calibration
from conedata.schema import NOT_IN_CROP, OCCLUDED, VISIBLE, parse_annotation
from conedata.storage import LocalStore
from conedata.synth import stereo
from conedata.synth.stereo import PlacedCone, Scene, StereoFrame, cone_shape, read_truth

CAM = ZED2_HD


def _scene_with(cones: list[PlacedCone], seed: int = 5) -> Scene:
    """A random scene's pose, light and ground with these cones instead of its own."""
    base = stereo.make_scene(np.random.default_rng(seed), CAM)
    paint = {
        c.id: tuple(np.array(p[::-1], np.float64) for p in stereo._PAINT[c.color]) for c in cones
    }
    return replace(base, cones=tuple(cones), paint=paint)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def frames() -> list[StereoFrame]:
    """Clean renders (no blur, noise or JPEG): two random frames and one staged one."""
    out = [
        stereo.render_frame(np.random.default_rng([11, 29, i]), CAM, clean=True) for i in range(2)
    ]
    staged = [
        PlacedCone(0, "blue_cone", 4.0, 0.05, 0.3),  # hides the left base of the next one
        PlacedCone(1, "yellow_cone", 4.6, 0.0, 0.1),
        PlacedCone(2, "blue_cone", 4.0, 4.9, 0.0),  # cut by the left border
        PlacedCone(3, "large_orange_cone", 3.5, -1.2, 0.5),
        PlacedCone(4, "orange_cone", 3.2, 0.9, 0.2),
    ]
    scene = _scene_with(staged)
    out.append(stereo.render_frame(np.random.default_rng(1), CAM, clean=True, scene=scene))
    return out


def _views(frames: list[StereoFrame]):  # type: ignore[no-untyped-def]
    for f in frames:
        for cone in f.scene.cones:
            for side in ("left", "right"):
                yield f, cone, side, f.views[cone.id][side]


def test_keypoints_are_projections_of_silhouette_points(frames: list[StereoFrame]) -> None:
    n = 0
    for f, cone, side, v in _views(frames):
        body = f.scene.to_body(v.keypoints3d)
        left, right = CAM.project(body)
        assert np.abs((left if side == "left" else right) - v.keypoints).max() < 1e-6
        # Each 3D point is on the body at its height, on a generator whose tangent plane holds
        # THIS view's optical centre: the silhouette as that camera sees it.
        shape = cone_shape(cone.color)
        centre = f.scene.view_centre(CAM, side)
        heights = [shape.plate, *shape.stripes[0], *shape.stripes[0][::-1], shape.plate]
        for p, h in zip(v.keypoints3d, heights, strict=True):
            theta = math.atan2(p[1] - cone.y, p[0] - cone.x)
            assert p[2] == pytest.approx(h, abs=1e-12)
            assert math.hypot(p[0] - cone.x, p[1] - cone.y) == pytest.approx(shape.radius(h))
            normal = np.array([math.cos(theta), math.sin(theta), shape.slope])
            assert abs((centre - p) @ normal) < 1e-9
        assert v.keypoints[0, 0] < v.keypoints[5, 0] and v.keypoints[2, 0] < v.keypoints[3, 0]
        n += 1
    assert n > 40


def test_disparities_match_fx_t_over_z(frames: list[StereoFrame]) -> None:
    f = frames[0]
    checked = 0
    for cone in f.scene.cones:
        lv, rv = f.views[cone.id]["left"], f.views[cone.id]["right"]
        z = f.scene.to_body(lv.keypoints3d)[:, 0]
        disparity = lv.keypoints[:, 0] - rv.keypoints[:, 0]
        # Each view sees its own silhouette points, a few mm apart on the body: within 0.05 px.
        assert np.abs(disparity - CAM.fx * CAM.baseline / z).max() < 0.05
        # The same 3D point in both views: exactly fx*T/Z, on the same row.
        left, right = CAM.project(f.scene.to_body(lv.keypoints3d))
        assert np.abs(left[:, 0] - right[:, 0] - CAM.fx * CAM.baseline / z).max() < 1e-9
        assert np.abs(left[:, 1] - right[:, 1]).max() == 0
        checked += 1
    assert checked >= 5


def _luma(img: np.ndarray, xy: np.ndarray) -> float:
    b, g, r = img[int(math.floor(xy[1])), int(math.floor(xy[0]))].astype(float)
    return 0.114 * b + 0.587 * g + 0.299 * r


def _generator_luma(
    f: StereoFrame,
    side: str,
    cone: PlacedCone,
    g0: np.ndarray,
    g1: np.ndarray,
    h: float,
    shift: float,
) -> float:
    """Luma of the view's pixel at height h on the generator through keypoints g0 (the plate's
    top) and g1 (the stripe's top), moved `shift` px sideways."""
    shape = cone_shape(cone.color)
    p = g0 + (h - shape.plate) / (shape.stripes[0][1] - shape.plate) * (g1 - g0)
    xy = CAM.project_view(f.scene.to_body(p[None]), side)[0] + [shift, 0.0]
    return _luma(f.left if side == "left" else f.right, xy)


def test_keypoints_lie_on_the_drawn_edges(frames: list[StereoFrame]) -> None:
    checked = 0
    for f, cone, side, v in _views(frames):
        if v.box is None or v.box[3] - v.box[1] < 40 or v.visibility != [VISIBLE] * 6:
            continue
        shape = cone_shape(cone.color)
        lo, hi = shape.stripes[0]
        band = hi - lo
        for base, top, inward in ((0, 2, 1.0), (5, 3, -1.0)):
            # Points on this view's silhouette line (the generator through the keypoints), a
            # little inside it: in the stripe between the keypoints' heights, body beyond them.
            # (The stripe's edges meet the outline tangentially, so stay clear of the corners.)
            g0, g1 = v.keypoints3d[base], v.keypoints3d[top]

            def luma(h: float, shift: float) -> float:
                return _generator_luma(f, side, cone, g0, g1, h, shift)  # noqa: B023 (used now)

            stripe = [luma(lo + t * band, 1.2 * inward) for t in (0.3, 0.5, 0.7)]
            body = [luma(lo - 0.35 * band, 1.2 * inward), luma(hi + 0.35 * band, 1.2 * inward)]
            if cone.color == "yellow_cone":  # a black stripe on yellow
                assert max(stripe) + 40 < min(body), (cone, side, stripe, body)
            else:  # white on blue or orange
                assert min(stripe) > max(body) + 40, (cone, side, stripe, body)
            # Just outside the silhouette at the stripe's middle: not the cone any more.
            assert abs(luma(lo + 0.5 * band, -1.5 * inward) - np.mean(stripe)) > 25
        checked += 1
    assert checked >= 4


def _inside_cone(p: np.ndarray, cone: PlacedCone, grow: float) -> np.ndarray:
    """Which of points p (N, 3) are inside the cone's solid (plate box and body), grown by `grow`."""
    s = cone_shape(cone.color)
    dx, dy, z = p[:, 0] - cone.x, p[:, 1] - cone.y, p[:, 2]
    c, sn = math.cos(cone.yaw), math.sin(cone.yaw)
    lx, ly = c * dx + sn * dy, -sn * dx + c * dy
    plate = (np.maximum(abs(lx), abs(ly)) <= s.half_base + grow) & (z <= s.plate + grow)
    r = s.r0 + (s.rt - s.r0) * (z - s.plate) / (s.height - s.plate)
    body = (z >= s.plate - grow) & (z <= s.height + grow) & (np.hypot(dx, dy) <= r + grow)
    return plate | body


def _ray_hidden(
    f: StereoFrame, side: str, target: PlacedCone, point: np.ndarray, grow: float
) -> bool:
    centre = f.scene.view_centre(CAM, side)
    t = np.linspace(0.0, 1.0, 4000)[:-8, None]
    ray = centre + t * (point - centre)
    return any(_inside_cone(ray, c, grow).any() for c in f.scene.cones if c.id != target.id)


def test_occlusion_and_border_flags(frames: list[StereoFrame]) -> None:
    counts = {VISIBLE: 0, OCCLUDED: 0, NOT_IN_CROP: 0}
    for f, cone, side, v in _views(frames):
        for p3, xy, vis in zip(v.keypoints3d, v.keypoints, v.visibility, strict=True):
            counts[vis] += 1
            if vis == NOT_IN_CROP:
                assert not (0 <= xy[0] <= CAM.width and 0 <= xy[1] <= CAM.height)
                continue
            # An independent ray test against the other cones' solids; grazing rays (hidden
            # when the solids grow by 3 mm, seen when they shrink) are ambiguous at 1/4 px.
            hidden_big = _ray_hidden(f, side, cone, p3, 0.003)
            hidden_small = _ray_hidden(f, side, cone, p3, -0.003)
            if hidden_big != hidden_small:
                continue
            assert (vis == OCCLUDED) == hidden_big, (cone, side, xy)
        if v.box is not None:
            x0, y0, x1, y1 = v.box
            assert 0 <= x0 < x1 <= CAM.width and 0 <= y0 < y1 <= CAM.height
            if v.visible_share == 1.0 and not v.truncated:
                # A cone nobody hides: its box is its keypoints' and silhouette's tight box.
                assert x0 <= v.keypoints[:, 0].min() and v.keypoints[:, 0].max() <= x1
                assert y0 <= v.keypoints[:, 1].min() <= v.keypoints[:, 1].max() <= y1
    assert counts[OCCLUDED] > 0 and counts[NOT_IN_CROP] > 0 and counts[VISIBLE] > 100

    staged = frames[-1]
    hidden = staged.views[1]["left"]
    assert hidden.visibility[0] == OCCLUDED and 0.3 < hidden.visible_share < 1.0
    cut = staged.views[2]["left"]
    assert cut.truncated and cut.box is not None and cut.box[0] == 0.0
    assert NOT_IN_CROP in cut.visibility
    # The right camera sees it further left: more of it is cut there.
    right = staged.views[2]["right"]
    assert right.box is None or right.box[2] < cut.box[2]


def test_truth_round_trips(frames: list[StereoFrame], tmp_path: Path) -> None:
    truths = [f.truth(f"frame_{i}", {0: 3}) for i, f in enumerate(frames)]
    path = tmp_path / "truth.jsonl"
    path.write_text("".join(stereo.truth_line(t) + "\n" for t in truths))
    back = read_truth(path)
    assert back == truths
    cone = back[-1].cones[0]
    assert cone.detection == 3 and cone.color == "blue_cone"
    # Position: the base centre in the left camera's body frame (x forward, y left, z up).
    body = frames[-1].scene.to_body(np.array([[4.0, 0.05, 0.0]]))[0]
    assert cone.position == pytest.approx(tuple(body))
    assert 3.9 < cone.position[0] < 4.1 and cone.position[2] < -0.8
    path.write_text(path.read_text() + '{"frame": "x", "cones": [{"id": 1}]}\n')
    with pytest.raises(ValueError, match=rf"truth.jsonl line {len(truths) + 1}: cones.0"):
        read_truth(path)


def test_detector_rates() -> None:
    assert stereo.miss_rate(5.0) == 0.02 and stereo.miss_rate(25.0) == pytest.approx(0.10)
    assert stereo.miss_rate(15.0) == pytest.approx(0.06)


def test_demo_stereo_builds(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    runner = CliRunner()
    res = runner.invoke(
        main, ["demo", "--stereo", "--frames", "2", "--seed", "3", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    names = sorted(p.stem for p in (out / "left").glob("*.jpg"))
    assert (
        names
        == sorted(p.stem for p in (out / "right").glob("*.jpg"))
        == sorted(p.stem for p in (out / "boxes").glob("*.txt"))
    )
    assert len(names) == 2 and all(n.startswith("synth_") for n in names)
    assert load_calibration(out / "calib.conf", (1280, 720)) == ZED2_HD
    truths = read_truth(out / "truth.jsonl")
    assert [t.frame for t in truths] == names
    store = LocalStore(out / "store")
    anns = {k: parse_annotation(store.read(k)) for k in store.list("annotations/")}
    labelled = [a for a in anns.values() if a.status == "labeled"]
    assert len(labelled) >= 10
    # A crop's label is its cone's truth moved by the crop's corner.
    first = truths[0]
    det = next(c for c in first.cones if c.detection is not None and c.left.visible_share == 1.0)
    name = f"{first.frame}_{det.detection}.jpg"
    info = store.read(f"crops/{name}.json")
    ann = anns[f"annotations/{name}.json"]
    import json

    x0, y0, _, _ = json.loads(info)["box"]
    assert ann.keypoints is not None
    for (ax, ay), (tx, ty), v in zip(
        ann.keypoints, det.left.keypoints, ann.visibility or [], strict=True
    ):
        if v:
            assert abs(ax - (tx - x0)) < 1e-3 and abs(ay - (ty - y0)) < 1e-3

    # `conedata crop` on the left frames (it finds the boxes through DIR/labels) cuts the same
    # crops, byte for byte.
    res = runner.invoke(
        main, ["crop", str(out / "left"), "--labels", "yolo", "--store", str(tmp_path / "again")]
    )
    assert res.exit_code == 0, res.output
    again = LocalStore(tmp_path / "again")
    imgs = sorted(store.list("cone_img/"))
    assert imgs == sorted(again.list("cone_img/"))
    assert all(store.read(k) == again.read(k) for k in imgs)
    assert all(store.read(k) == again.read(k) for k in store.list("crops/"))

    # One process: a fork after this process ran OpenCV threads (the renderer) can hang.
    build = [
        "build",
        "--store",
        str(out / "store"),
        "--out",
        str(tmp_path / "rel"),
        "--workers",
        "1",
    ]
    res = runner.invoke(main, build)
    assert res.exit_code == 0, res.output
    assert (tmp_path / "rel" / "manifest.json").exists()

    again_res = runner.invoke(main, ["demo", "--stereo", "--frames", "1", "--out", str(out)])
    assert again_res.exit_code == 2 and "is not empty" in again_res.output
    assert len(again_res.output.strip().splitlines()) == 1


def test_demo_stereo_same_bytes_in_processes(tmp_path: Path) -> None:
    from conedata.synth.stereo_demo import write_stereo_demo

    one = write_stereo_demo(tmp_path / "one", 4, 21, progress=False)
    two = write_stereo_demo(tmp_path / "two", 4, 21, progress=False, workers=2)
    assert one == two

    def files(root: Path) -> dict[str, bytes]:
        return {
            str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
        }

    a, b = files(tmp_path / "one"), files(tmp_path / "two")
    assert a.keys() == b.keys() and len(a) > 20
    assert all(a[k] == b[k] for k in a)
