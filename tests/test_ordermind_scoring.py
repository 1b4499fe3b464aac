"""The pick-face errors: the geometry of the most upward face, and their sums over samples."""

import math

import numpy as np
import pytest

pytest.importorskip("torch")

from scipy.spatial.transform import Rotation  # noqa: E402

from labelkit.ordermind.predict import Box, Prediction  # noqa: E402
from labelkit.ordermind.scoring import (  # noqa: E402
    PickErrors,
    Scores,
    pick_face_errors,
    pick_fields,
    pick_of,
)
from labelkit.ordermind.train_config import Validation  # noqa: E402
from tests.fixtures.synthetic_samples import synthetic_sample  # noqa: E402

EYE = np.eye(3)[None]


def test_pick_face_errors_compare_the_most_upward_faces():
    c, e = np.array([[0.0, 0.0, 0.05]]), np.array([[0.10, 0.06, 0.04]])
    centre, height, normal = pick_face_errors(c + [0.02, 0, 0], EYE, e, c, EYE, e)
    assert centre == pytest.approx([0.02]) and height == pytest.approx([0.0])
    assert normal == pytest.approx([0.0], abs=1e-6)
    # lying on its long side: the up face is the +x face of the box, 5 cm above the centre
    on_side = Rotation.from_euler("y", -90, degrees=True).as_matrix()[None]
    centre, height, normal = pick_face_errors(c, on_side, e, c, EYE, e)
    assert height == pytest.approx([0.05 - 0.02]) and centre == pytest.approx([0.03])
    assert normal == pytest.approx([0.0], abs=1e-6)  # both faces point up
    tilted = Rotation.from_euler("x", 20, degrees=True).as_matrix()[None]
    assert pick_face_errors(c, tilted, e, c, EYE, e)[2] == pytest.approx([20.0])
    upside_down = Rotation.from_euler("x", 180, degrees=True).as_matrix()[None]
    assert pick_face_errors(c, upside_down, e, c, EYE, e)[0] == pytest.approx([0.0], abs=1e-9)


def boxes_of(sample, shift=(0.0, 0.0, 0.0)) -> Prediction:
    boxes = [
        Box(i, o.id, o.category, 0.9, -float(i), (np.asarray(o.center_world) + shift).tolist(),
            list(o.extent), list(o.quat_world))
        for i, o in enumerate(sample.objects)
    ]  # fmt: skip
    return Prediction(sample.sample_id, boxes, [b.object_id for b in boxes], 0.0)


def test_scores_sum_pick_errors_of_matched_detections():
    sample = synthetic_sample(np.random.default_rng(3), 64, 48, 4)
    cats = sorted({o.category for o in sample.objects})
    scores = Scores(cats)
    scores.add(boxes_of(sample), sample)
    scores.add(boxes_of(sample, (0.03, 0.0, 0.0)), sample)  # 3 cm off: matched, out of tolerance
    r = scores.result()
    assert r.samples == 2 and r.pick.matched == 8
    assert r.pick.centre_within == pytest.approx(0.5) and r.pick.normal_within == 1.0
    assert r.pick.centre_median == pytest.approx(0.015) and r.pick.height_median < 1e-9
    assert "8 matched: centre 1.50 cm median (50 % within 1.5 cm)" in r.text()
    assert r.to_json()["pick"]["matched"] == 8
    nothing = Scores(cats)
    nothing.add(boxes_of(sample, (0.0, 0.0, 1.0)), sample)  # too far to match any object
    r = nothing.result()
    assert r.pick.matched == 0 and math.isnan(r.pick.centre_median)
    assert r.to_json()["pick"]["centre_median"] is None
    assert "no detection matched a true object" in r.text()


def test_validation_holds_the_pick_errors_flat():
    errors = PickErrors(5, 0.02, 0.4, 0.01, 9.0, 0.8)
    v = Validation(3, 0.5, 1.0, 0.7, **pick_fields(errors))
    assert pick_of(v) == errors
    assert pick_of(Validation(3, 0.5, 1.0)).matched == 0


def test_best_f1_threshold_trades_false_positives_for_misses():
    from labelkit.ordermind.evaluation import best_f1_threshold

    scores = np.array([0.9, 0.8, 0.6, 0.4, 0.2, 0.1])
    hits = np.array([True, True, False, True, False, False])
    # at 0.5: TP 2, FP 1, FN 2 -> 4/7; at 0.3: TP 3, FP 1, FN 1 -> 6/8; at 0.05: 6/11
    t, f1 = best_f1_threshold(scores, hits, 4, (0.05, 0.3, 0.5), fallback=0.3)
    assert t == 0.3 and f1 == pytest.approx(0.75)
    assert best_f1_threshold(scores, np.zeros(6, bool), 4, (0.05, 0.5), 0.25) == (0.25, 0.0)
