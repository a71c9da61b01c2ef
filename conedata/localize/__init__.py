"""Cones in 3D from stereo frames and the model's keypoints (issue 29; docs/design.md).

    match.py       a left box's right box: NCC along the epipolar rows, sub-pixel peak
    estimate.py    disparity (the paper's mean, the robust one) -> point, covariance, flags
    baselines.py   box-centre disparity, SIFT + FLANN
    run.py         frames, boxes, crops, the model: a record per cone and method
    output.py      JSON Lines (ConeArrayWithCovariance-shaped) and the CSV
    evaluation.py  against a demo's truth.jsonl, per 5 m bin and method
    plot.py        error against range; a bird's-eye view with error ellipses
"""
