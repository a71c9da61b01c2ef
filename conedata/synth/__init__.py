"""Synthetic cone crops with exact keypoints: demo data, tests and benchmarks.

    cone.py    a cone in its own frame (polygons, keypoints) and the map that fits it into a crop
    paint.py   drawing it: layer coverage, ground, light, paint, blur, noise
    crops.py   crops of a seed: frames, encoding, many at once (in processes)
    demo.py    the demo store: crops and a mix of labels, rejections and unlabelled crops
    stereo.py  stereo frames of a track rendered from 3D cones, detector boxes, truth.jsonl
    stereo_demo.py  `demo --stereo`: the frames, calib.conf, boxes, truth and a crop store
"""

from .cone import MAX_SIZE, MIN_SIZE
from .crops import SOURCE_PREFIX, SynthCrop, frame_plan, generate, is_synthetic, make_crop
from .demo import DEMO_TIME, HARD_CASE_RATES, demo_annotation, write_demo_store
from .paint import COLOR_WEIGHTS, Rendered, render_cone

__all__ = [
    "COLOR_WEIGHTS", "DEMO_TIME", "HARD_CASE_RATES", "MAX_SIZE", "MIN_SIZE", "SOURCE_PREFIX", "Rendered", "SynthCrop",
    "demo_annotation", "frame_plan", "generate", "is_synthetic", "make_crop", "render_cone",
    "write_demo_store",
]
