"""Two-view geometry with several estimators, and the corner detector (vio_ros.core.vo)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import pytest

from vio_ros.core.vo import features, two_view

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _forward_pair(seed: int = 0, n: int = 300, outliers: int = 60) -> tuple[Any, Any, Any]:
    """Points 5-40 m ahead seen before and after 1 m forward with a 2 deg yaw; some outliers."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-3, 2, n), rng.uniform(5, 40, n)])
    yaw = np.radians(2.0)
    R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    t = -R @ np.array([0.0, 0.0, 1.0])  # x1 = R x0 + t, the camera 1 m forward
    uv0 = (X @ K.T)[:, :2] / X[:, 2:3]
    X1 = X @ R.T + t
    uv1 = (X1 @ K.T)[:, :2] / X1[:, 2:3] + rng.normal(0, 0.3, (n, 2))
    uv1[:outliers] += rng.uniform(-40, 40, (outliers, 2))
    return uv0, uv1, t / np.linalg.norm(t)


def _count_calls(monkeypatch: pytest.MonkeyPatch) -> tuple[list[int], list[int]]:
    """Count the essential-matrix and homography estimators run: (methods E, methods H)."""
    calls_e: list[int] = []
    calls_h: list[int] = []
    real_e, real_h = cv2.findEssentialMat, cv2.findHomography

    def count_e(*args: Any, **kw: Any) -> Any:
        calls_e.append(kw["method"])
        return real_e(*args, **kw)

    def count_h(*args: Any, **kw: Any) -> Any:
        calls_h.append(args[2])
        return real_h(*args, **kw)

    monkeypatch.setattr(cv2, "findEssentialMat", count_e)
    monkeypatch.setattr(cv2, "findHomography", count_h)
    return calls_e, calls_h


def test_essential_recovers_forward_motion_and_rejects_outliers() -> None:
    uv0, uv1, t_true = _forward_pair()
    ess = two_view.find_essential(uv0, uv1, K, 1.5)
    assert ess is not None
    # an outlier shifted along its epipolar line cannot be told apart: most are
    assert ess.count >= 220 and ess.inliers[:60].sum() <= 15
    _R, t, front = two_view.recover_pose(ess.M, uv0, uv1, K, ess.inliers)
    assert float(t @ t_true) > 0.999
    assert front.sum() >= 200


def test_essential_survives_an_estimator_that_returns_nothing(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """On real forward tracks OpenCV 5.1's USAC returns no model: the others must answer."""
    real = cv2.findEssentialMat

    def usac_fails(*args: Any, **kw: Any) -> Any:
        if kw.get("method") == cv2.USAC_MAGSAC:
            return None, None
        return real(*args, **kw)

    monkeypatch.setattr(cv2, "findEssentialMat", usac_fails)
    uv0, uv1, t_true = _forward_pair(1)
    ess = two_view.find_essential(uv0, uv1, K, 1.5)
    assert ess is not None and ess.method != "usac_normalized"
    _, t, _ = two_view.recover_pose(ess.M, uv0, uv1, K, ess.inliers)
    assert float(t @ t_true) > 0.999


def test_essential_gives_none_when_every_estimator_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: Any, **kw: Any) -> Any:
        raise cv2.error("estimator failed")

    monkeypatch.setattr(cv2, "findEssentialMat", broken)
    uv0, uv1, _ = _forward_pair(2)
    assert two_view.find_essential(uv0, uv1, K, 1.5) is None
    assert two_view.find_essential(uv0[:5], uv1[:5], K, 1.5) is None  # too few pairs


def test_once_every_point_fits_the_other_estimators_are_not_run(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A still camera (every pair fits any model): one estimator each, the same answer."""
    calls_e, calls_h = _count_calls(monkeypatch)
    rng = np.random.default_rng(6)
    uv = rng.uniform([0, 0], [640, 480], (150, 2))
    still = uv + rng.normal(0.0, 0.05, uv.shape)
    ess = two_view.find_essential(uv, still, K, 1.5)
    hom = two_view.find_homography(uv, still, 1.5)
    assert ess is not None and ess.count == 150 and hom is not None and hom.count == 150
    # the first essential and the first homography estimator only
    assert len(calls_e) == 1 and len(calls_h) == 1
    calls_e.clear()
    a, b, _ = _forward_pair(7)  # outliers: every estimator has its say
    two_view.find_essential(a, b, K, 1.5)
    assert len(calls_e) == 3


def test_homography_explains_a_rotation_better_than_a_translation() -> None:
    rng = np.random.default_rng(3)
    uv0 = rng.uniform([0, 0], [640, 480], (200, 2))
    yaw = np.radians(3.0)
    R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    H = K @ R @ np.linalg.inv(K)
    p = np.hstack([uv0, np.ones((200, 1))]) @ H.T
    uv1 = p[:, :2] / p[:, 2:3]
    rot = two_view.find_homography(uv0, uv1, 1.5)
    assert rot is not None and rot.count == 200
    a, b, _ = _forward_pair(4, outliers=0)
    fwd = two_view.find_homography(a, b, 1.5)
    assert fwd is not None and fwd.count < 0.6 * len(a)


def test_sampson_distance_is_zero_on_the_epipolar_geometry_and_grows_off_it() -> None:
    uv0, uv1, _ = _forward_pair(5, outliers=0)
    ess = two_view.find_essential(uv0, uv1, K, 1.5)
    assert ess is not None
    n0, n1 = two_view.normalize(uv0, K), two_view.normalize(uv1, K)
    d = two_view.sampson_px(ess.M, n0, n1, 500.0)
    assert np.median(d) < 0.5
    shifted = two_view.normalize(uv1 + np.array([0.0, 10.0]), K)
    assert np.median(two_view.sampson_px(ess.M, n0, shifted, 500.0)) > 2.0


# ---------------------------------------------------------------------- features
def test_valid_region_excludes_a_rectification_border() -> None:
    img = np.full((200, 300), 120, np.uint8)
    img[:, :12] = 0  # black border on the left
    img[190:, :] = 0  # and at the bottom
    mask = features.valid_region_mask(img, margin=16)
    assert not mask[:, :12 + 16].any()
    assert not mask[190 - 16:, :].any()
    assert mask[100, 150] == 255
    # a dark object inside the image is not a border
    img2 = np.full((200, 300), 120, np.uint8)
    img2[80:120, 130:170] = 0
    assert features.valid_region_mask(img2, margin=16)[100, 150] == 255


def test_corners_spread_over_weak_texture_beside_strong() -> None:
    rng = np.random.default_rng(0)
    img = np.full((240, 480), 128, np.uint8)
    strong = (rng.random((24, 24)) > 0.5).astype(np.uint8) * 200 + 20  # high contrast
    weak = (rng.random((24, 24)) > 0.5).astype(np.uint8) * 30 + 110  # low contrast
    img[:, :240] = cv2.resize(strong, (240, 240), interpolation=cv2.INTER_NEAREST)
    img[:, 240:] = cv2.resize(weak, (240, 240), interpolation=cv2.INTER_NEAREST)
    img = np.asarray(cv2.GaussianBlur(img, (0, 0), 1.0), np.uint8)  # FAST skips perfect steps
    det = features.CornerDetector(7, 8.0, 48.0)
    pts, _resp = det.detect(img, features.valid_region_mask(img), 120)
    assert len(pts) == 120
    right = pts[:, 0] >= 240
    assert right.sum() >= 40  # without the grid rounds the strong half takes them all
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() >= 1.0
    assert len(det.detect(img, features.valid_region_mask(img), 0)[0]) == 0


def test_corners_of_a_larger_mask_filtered_by_a_smaller_are_its_own() -> None:
    # a keyframe runs FAST once and filters its corners per mask (search, then new features):
    # that must be what FAST gives with the smaller mask itself
    rng = np.random.default_rng(3)
    img = np.asarray(cv2.resize((rng.random((60, 80)) * 255).astype(np.uint8), (320, 240),
                                interpolation=cv2.INTER_LINEAR), np.uint8)
    det = features.CornerDetector(7, 8.0, 48.0)
    valid = features.valid_region_mask(img)
    free = features.free_mask(valid, rng.uniform([0, 0], [320, 240], (60, 2)), 12.0)
    pts, resp = det.corners(img, valid)
    own_pts, own_resp = det.corners(img, free)
    keep = features.inside(pts, free)
    assert 0 < keep.sum() < len(pts)
    assert np.array_equal(pts[keep], own_pts) and np.array_equal(resp[keep], own_resp)
    a, b = det.select(pts[keep], resp[keep], 50), det.detect(img, free, 50)
    assert np.array_equal(a[0], b[0])


def test_estimators_on_a_pool_give_the_same_models() -> None:
    """Run side by side on threads, the estimators' best model is the sequential one."""
    from concurrent.futures import ThreadPoolExecutor
    a, b, _ = _forward_pair(7)
    with ThreadPoolExecutor(2) as pool:
        for seq, par in ((two_view.find_essential(a, b, K, 1.5),
                          two_view.find_essential(a, b, K, 1.5, pool=pool)),
                         (two_view.find_homography(a, b, 1.5),
                          two_view.find_homography(a, b, 1.5, pool=pool))):
            assert seq is not None and par is not None
            assert seq.method == par.method
            np.testing.assert_array_equal(seq.M, par.M)
            np.testing.assert_array_equal(seq.inliers, par.inliers)
        assert two_view.start_essential(a[:5], b[:5], K, 1.5, pool=pool) is None


def test_corner_selection_by_whole_responses_matches_the_general_sort() -> None:
    """
    Select the same corners by the combined key as by the general sort.

    FAST's whole-number responses take one combined sort key; responses that are not whole
    (shifted by a constant: the same order) take the general sort.
    """
    rng = np.random.default_rng(11)
    pts = rng.uniform([0, 0], [640, 480], (3000, 2)).astype(np.float32)
    resp = rng.integers(7, 60, 3000).astype(np.float64)  # many ties, as FAST has
    det = features.CornerDetector(7, 12.0, 48.0)
    whole = det.select(pts, resp, 300)
    shifted = det.select(pts, resp + 0.5, 300)
    assert len(whole[0]) == 300
    np.testing.assert_array_equal(whole[0], shifted[0])
    np.testing.assert_array_equal(whole[1] + 0.5, shifted[1])
    cell = rng.integers(0, 50, 3000)
    np.testing.assert_array_equal(features._by_cell_then_response(cell, resp),
                                  np.lexsort((-resp, cell)))


@pytest.mark.parametrize("pooled", [False, True])
def test_a_model_that_explains_enough_pairs_ends_the_search(
        monkeypatch: pytest.MonkeyPatch, pooled: bool) -> None:
    """
    Run the later estimators only while the best model leaves too many pairs unexplained.

    3 of 300 pairs are outliers: at 95 % the first estimator's model is kept, alone; at 100 %
    (and with 60 outliers at 95 %) every estimator runs. With a pool the same.
    """
    from concurrent.futures import ThreadPoolExecutor
    calls_e, _ = _count_calls(monkeypatch)
    a, b, t_true = _forward_pair(8, outliers=3)
    with ThreadPoolExecutor(2) as pool:
        p = pool if pooled else None
        ess = two_view.find_essential(a, b, K, 1.5, pool=p, enough_ratio=0.95)
        assert ess is not None and ess.method == "usac_normalized" and ess.count >= 285
        assert calls_e == [cv2.USAC_MAGSAC]
        _, t, _ = two_view.recover_pose(ess.M, a, b, K, ess.inliers)
        assert float(t @ t_true) > 0.999
        calls_e.clear()
        every = two_view.find_essential(a, b, K, 1.5, pool=p)
        assert every is not None and len(calls_e) == 3 and every.count >= ess.count
        calls_e.clear()
        c, d, _ = _forward_pair(9)  # 60 outliers: no model explains 95 %
        assert two_view.find_essential(c, d, K, 1.5, pool=p, enough_ratio=0.95) is not None
        assert len(calls_e) == 3


def test_an_estimator_that_returns_nothing_is_followed_by_the_others(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The early stop needs a model: a first estimator that answers nothing starts the rest."""
    from concurrent.futures import ThreadPoolExecutor
    real = cv2.findEssentialMat
    calls: list[int] = []

    def usac_fails(*args: Any, **kw: Any) -> Any:
        calls.append(kw["method"])
        if kw.get("method") == cv2.USAC_MAGSAC:
            return None, None
        return real(*args, **kw)

    monkeypatch.setattr(cv2, "findEssentialMat", usac_fails)
    a, b, _ = _forward_pair(8, outliers=3)
    with ThreadPoolExecutor(2) as pool:
        ess = two_view.find_essential(a, b, K, 1.5, pool=pool, enough_ratio=0.95)
    assert ess is not None and ess.method == "ransac" and ess.count >= 285
    assert calls[0] == cv2.USAC_MAGSAC and cv2.RANSAC in calls


def test_waiting_count_is_where_the_homography_ratio_crosses_its_limit() -> None:
    from vio_ros.core.vo.initializer import homography_ratio, waiting_count
    for r in (0.3, 0.5, 0.6, 0.75, 0.9):
        for n_e in (0, 1, 2, 7, 100, 231, 1000):
            m = waiting_count(n_e, r)
            assert homography_ratio(m, n_e) > r
            assert m == 0 or homography_ratio(m - 1, n_e) <= r


def test_the_homography_is_estimated_only_where_it_can_decide(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """
    Estimate the homography only when its answer can make the VO wait.

    Forward motion: the essential matrix explains so many tracks that even a homography of all
    of them could not make the VO wait: none is estimated, the map starts. A homography that
    explains more tracks than the essential matrix: it is estimated, and the VO waits.
    """
    from vio_ros.core.options import VoOptions
    from vio_ros.core.vo.initializer import Initializer
    calls_e, calls_h = _count_calls(monkeypatch)
    o = VoOptions()
    a, b, _ = _forward_pair(10, outliers=3)
    init = Initializer(K, o)
    init.restart(0)
    found = init.step(a, b, None)
    assert found is not None and init.last.reason == "ok"
    assert not calls_h and not init.last.homography_estimated
    assert init.last.homography_ratio <= o.init_max_homography_ratio
    # a homography that explains more tracks than the essential matrix: it is estimated, the
    # search stops once it makes the VO wait, and the VO waits. The essential matrix's
    # estimators all answer with the forward motion's (x1' E x0 = 0); 90 pairs follow it, 210 a
    # pure 4 deg yaw (a homography)
    yaw = np.radians(2.0)
    R_f = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    t_f = -R_f @ np.array([0.0, 0.0, 1.0])
    E_f = np.array([[0, -t_f[2], t_f[1]], [t_f[2], 0, -t_f[0]], [-t_f[1], t_f[0], 0]]) @ R_f

    def forward_e(*args: Any, **kw: Any) -> Any:
        calls_e.append(kw["method"])
        return E_f, None

    monkeypatch.setattr(cv2, "findEssentialMat", forward_e)
    a, b, _ = _forward_pair(11, n=90, outliers=0)
    rng = np.random.default_rng(12)
    uv0 = rng.uniform([20, 20], [620, 460], (210, 2))
    yaw = np.radians(4.0)
    R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    p = np.hstack([uv0, np.ones((210, 1))]) @ (K @ R @ np.linalg.inv(K)).T
    uv1 = p[:, :2] / p[:, 2:3]
    init.restart(0)
    calls_e.clear()
    assert init.step(np.vstack([a, uv0]), np.vstack([b, uv1]), None) is None
    last = init.last
    assert 90 <= last.essential_inliers < 120 and len(calls_e) == 3
    assert last.homography_estimated and last.reason.startswith("a homography explains")
    assert last.homography_ratio > o.init_max_homography_ratio
    assert len(calls_h) == 1  # the first one's 210 were enough to wait: the rest not run


def test_opencv_answers_split_into_finite_models() -> None:
    """None, one 3x3, several stacked (the 5-point solver's up to 10), a non-finite one dropped."""
    a, b, c = np.eye(3), 2.0 * np.eye(3), np.full((3, 3), np.nan)
    assert two_view._models(None) == []
    assert len(two_view._models(a)) == 1
    got = two_view._models(np.vstack([a, c, b]))
    assert len(got) == 2
    np.testing.assert_array_equal(got[0], a)
    np.testing.assert_array_equal(got[1], b)
    for bad in (np.zeros((4, 3)), np.zeros((3, 4)), np.zeros(9), np.zeros((0, 3))):
        assert two_view._models(bad) == []
