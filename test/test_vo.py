"""Monocular VO on rendered sequences, its bundle adjustment, and the gyro prior."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vio_ros.core.evaluation.alignment import ate_rms, umeyama
from vio_ros.core.geometry import quats_to_rots, so3_exp, so3_log
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.euroc import EurocDataset, read_euroc_dataset
from vio_ros.core.options import VoOptions
from vio_ros.core.vio import GyroIntegrator, bias_free_rotation, camera_rotation_prior
from vio_ros.core.vo import ba
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.odometry import VisualOdometry, VoResult, VoState
from vio_ros.core.vo.tracks import GyroRotation


def run_vo(ds: EurocDataset, frames: list[int] | None = None,
           blank: set[int] | None = None, defer: bool = False,
           vo: VisualOdometry | None = None) -> list[VoResult]:
    vo = vo or VisualOdometry(CameraModel.from_config(ds.camera))
    out = []
    for k in frames if frames is not None else range(len(ds.frame_ns)):
        img = ds.image(k)
        if blank and k in blank:
            img = np.zeros_like(img)
        out.append(vo.process(img, ds.frame_ns[k], defer_mapping=defer))
        if defer and k % 2:
            vo.flush()  # as the node's VO thread does; else the next frame runs it
    return out


def camera_truth(ds: EurocDataset, t_ns: np.ndarray) -> np.ndarray:
    assert ds.gt is not None
    g = ds.gt.interpolate(t_ns)
    return np.asarray(g.p + np.einsum("nij,j->ni", quats_to_rots(g.q), ds.camera.T_BS[:3, 3]))


@pytest.fixture(scope="module")
def drive(rendered_drive: Path) -> EurocDataset:
    return read_euroc_dataset(rendered_drive)


@pytest.mark.parametrize("defer", [False, True])
def test_vo_tracks_a_rendered_drive_with_small_error(drive: EurocDataset, defer: bool) -> None:
    res = run_vo(drive, defer=defer)
    first = next(k for k, r in enumerate(res) if r.state is VoState.TRACKING)
    assert all(r.state is VoState.TRACKING for r in res[first:])
    # the standstill (2 s) is not motion: initialisation waits for parallax
    assert (drive.frame_ns[first] - drive.frame_ns[0]) * 1e-9 > 1.5
    assert {r.map_id for r in res[first:]} == {0}
    t = np.array([r.t_ns for r in res[first:]])
    p_vo = np.array([r.T_VC[:3, 3] for r in res[first:]])  # type: ignore[index]
    p_gt = camera_truth(drive, t)
    al = umeyama(p_vo, p_gt, with_scale=True)
    path = float(np.sum(np.linalg.norm(np.diff(p_gt, axis=0), axis=1)))
    assert path > 30.0
    assert ate_rms(p_vo, p_gt, al) < 0.005 * path
    # the scale is consistent: first and second half agree within 3 %
    h = len(t) // 2
    s1 = umeyama(p_vo[:h], p_gt[:h], with_scale=True).scale
    s2 = umeyama(p_vo[h:], p_gt[h:], with_scale=True).scale
    assert abs(s1 / s2 - 1.0) < 0.03
    # rotations: VO relative rotations match the truth's
    g = drive.gt.interpolate(t)  # type: ignore[union-attr]
    R_WC = quats_to_rots(g.q) @ drive.camera.T_BS[:3, :3]
    R_VC = np.array([r.T_VC[:3, :3] for r in res[first:]])  # type: ignore[index]
    d_vo = R_VC[0].T @ R_VC[-1]
    d_gt = R_WC[0].T @ R_WC[-1]
    angle = np.degrees(np.arccos(np.clip((np.trace(d_vo.T @ d_gt) - 1) / 2, -1, 1)))
    assert angle < 1.0
    # covariances are positive definite, inliers reported
    cov = res[-1].covariance
    assert cov is not None and np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.mean([r.inliers for r in res[first:]]) > 60


@pytest.mark.parametrize("defer", [False, True])
def test_vo_finds_its_map_again_after_an_occlusion(drive: EurocDataset, defer: bool) -> None:
    """0.4 s of black frames: the lost map is found again, in the same unit and place."""
    n = len(drive.frame_ns)
    gap = set(range(n // 2, n // 2 + 8))
    vo = VisualOdometry(CameraModel.from_config(drive.camera))
    res = run_vo(drive, blank=gap, defer=defer, vo=vo)
    states = [r.state for r in res]
    assert states[min(gap)] is VoState.LOST
    assert all(states[k] is not VoState.TRACKING for k in sorted(gap))
    back = max(gap) + 1
    assert all(r.state is VoState.TRACKING for r in res[back:])  # on the first frame after it
    assert {r.map_id for r in res if r.state is VoState.TRACKING} == {0}
    assert vo.stats.relocalizations == 1 and vo.stats.reinitializations == 0
    # one Sim(3) from before the gap holds after it: the same map, its unit and its frame
    first = next(k for k, r in enumerate(res) if r.state is VoState.TRACKING)
    before = res[first:min(gap)]
    after = res[back:]
    p_b = np.array([r.T_VC[:3, 3] for r in before])  # type: ignore[index]
    p_a = np.array([r.T_VC[:3, 3] for r in after])  # type: ignore[index]
    g_b = camera_truth(drive, np.array([r.t_ns for r in before]))
    g_a = camera_truth(drive, np.array([r.t_ns for r in after]))
    al = umeyama(p_b, g_b, with_scale=True)
    moved = al.apply(p_a[:20]) - g_a[:20]  # the first second after the gap
    path = float(np.sum(np.linalg.norm(np.diff(g_b, axis=0), axis=1)))
    assert float(np.max(np.linalg.norm(moved, axis=1))) < 0.01 * path
    # the unit either side of the gap (2 s each): the map's own, not a new one's. Over the whole
    # drive the VO's unit drifts (7 seeds of this drive: up to 2.1 %), 2 s either side up to 1.2 %
    k = 40
    s_b = umeyama(p_b[-k:], g_b[-k:], with_scale=True).scale
    s_a = umeyama(p_a[:k], g_a[:k], with_scale=True).scale
    assert abs(s_a / s_b - 1.0) < 0.02


def test_vo_reinitialises_with_a_new_map_after_an_occlusion(drive: EurocDataset) -> None:
    """Without relocalisation the same gap starts a new map."""
    n = len(drive.frame_ns)
    gap = set(range(n // 2, n // 2 + 8))  # 0.4 s of black frames
    vo = VisualOdometry(CameraModel.from_config(drive.camera), VoOptions(relocalize_max_s=0.0))
    res = run_vo(drive, blank=gap, vo=vo)
    states = [r.state for r in res]
    assert VoState.LOST in [states[k] for k in sorted(gap)]
    assert all(states[k] is not VoState.TRACKING for k in sorted(gap)[1:])
    after = res[max(gap) + 1:]
    tracked = [r for r in after if r.state is VoState.TRACKING]
    assert len(tracked) > 0.6 * len(after)
    before_ids = {r.map_id for r in res[:min(gap)] if r.state is VoState.TRACKING}
    assert before_ids == {0} and {r.map_id for r in tracked} == {1}
    assert vo.stats.relocalizations == 0


def test_static_camera_never_initialises(drive: EurocDataset) -> None:
    vo = VisualOdometry(CameraModel.from_config(drive.camera))
    img = drive.image(len(drive.frame_ns) // 2)
    rng = np.random.default_rng(0)
    for k in range(60):
        noisy = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
        r = vo.process(noisy, 1_000_000_000 + k * 50_000_000)
        assert r.state is VoState.INITIALIZING and r.T_VC is None


def test_pure_rotation_with_the_gyro_prior_does_not_initialise() -> None:
    from vio_ros.core.sim.renderer import PinholeCamera, render
    from vio_ros.core.sim.world import room_world
    from vio_ros.core.trajectory import Trajectory

    path = Trajectory(np.array([0, 10**9], dtype=np.int64), np.zeros((2, 3)),
                      np.tile([1.0, 0, 0, 0], (2, 1)))
    planes = room_world(path)
    cam = PinholeCamera(width=640, height=480, near_m=0.1)
    cam.K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    model = CameraModel(cam.K, 640, 480)
    vo = VisualOdometry(model)
    R_WC0 = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # looking along +x
    R_prev = R_WC0
    for k in range(40):  # pan 1 deg per frame about the camera's vertical axis
        R_WC = R_WC0 @ so3_exp(np.array([0.0, np.radians(1.0) * k, 0.0]))
        img = render(planes, R_WC, np.zeros(3), cam)
        r = vo.process(img, k * 50_000_000, R_prev.T @ R_WC)
        R_prev = R_WC
        assert r.state is not VoState.TRACKING


def test_bad_images_raise_data_errors(drive: EurocDataset) -> None:
    vo = VisualOdometry(CameraModel.from_config(drive.camera))
    with pytest.raises(DataError, match="size"):
        vo.process(np.zeros((10, 10), np.uint8), 1)
    with pytest.raises(DataError, match="grey"):
        vo.process(np.zeros((600, 800, 3), np.uint8), 1)
    vo.process(drive.image(0), 5)
    with pytest.raises(DataError, match="does not increase"):
        vo.process(drive.image(1), 5)


def test_vo_options_are_validated() -> None:
    from vio_ros.core.options import OptionsError

    with pytest.raises(OptionsError, match="ba_fixed"):
        VoOptions(ba_window=2, ba_fixed=2).validate()
    with pytest.raises(OptionsError, match="max_features"):
        VoOptions(max_features=0).validate()
    VoOptions(ground_camera_pitch_deg=0.0).validate()  # 0 is a pitch, not a missing value
    with pytest.raises(OptionsError, match="ground_camera_pitch_deg"):
        VoOptions(ground_camera_pitch_deg=85.0).validate()
    with pytest.raises(OptionsError, match="ground_max_step"):
        VoOptions(ground_max_step=0.6).validate()


def _ba_problem(seed: int) -> tuple[ba.BaProblem, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0, 400], [0, 600.0, 300], [0, 0, 1]])
    nk, npt = 5, 150
    X = rng.uniform([-8, -4, 6], [8, 4, 25], (npt, 3))
    R = np.array([so3_exp(rng.normal(0, 0.02, 3)) for _ in range(nk)])
    t = np.array([[0.1 * k, 0.0, -0.6 * k] for k in range(nk)])
    kf, pt, uv = [], [], []
    for k in range(nk):
        p = X @ R[k].T + t[k]
        proj = p[:, :2] / p[:, 2:] * 600 + [400, 300]
        for j in range(npt):
            kf.append(k)
            pt.append(j)
            uv.append(proj[j] + rng.normal(0, 0.3, 2))
    fixed = np.array([True, True, False, False, False])
    R0 = np.array([R[k] if fixed[k] else so3_exp(rng.normal(0, 0.004, 3)) @ R[k]
                   for k in range(nk)])
    t0 = t + np.where(fixed[:, None], 0.0, rng.normal(0, 0.05, (nk, 3)))
    X0 = X + rng.normal(0, 0.3, X.shape)
    pb = ba.BaProblem(R0, t0, fixed, X0, np.array(kf), np.array(pt), np.array(uv), K)
    return pb, t, X


def test_schur_bundle_adjustment_matches_scipy_least_squares() -> None:
    pb, t_true, _ = _ba_problem(1)
    before = np.median(ba.reprojection_errors(pb.R_CV, pb.t_CV, pb.points, pb.obs_kf,
                                              pb.obs_pt, pb.obs_uv, pb.K))
    ours = ba.solve(pb, 15)
    ref = ba.solve_scipy(pb, 200)
    assert before > 5.0
    assert np.median(ours.errors) < 0.5 and np.median(ref.errors) < 0.5
    assert np.median(ours.errors) <= np.median(ref.errors) * 1.02
    np.testing.assert_allclose(ours.t_CV, ref.t_CV, atol=0.01)
    np.testing.assert_allclose(ours.t_CV, t_true, atol=0.03)
    # the fixed keyframes did not move
    np.testing.assert_array_equal(ours.t_CV[:2], pb.t_CV[:2])


def test_ba_jacobians_match_finite_differences() -> None:
    """The written-out pose and point Jacobians against central differences of the residuals."""
    pb, _, _ = _ba_problem(3)
    R, t, X = pb.R_CV, pb.t_CV, pb.points
    p_C, RX, _ = ba._project(R, t, X, pb)
    J_pose, J_pt = ba._jacobians(R, RX, p_C, pb)
    num_pose, num_pt = np.zeros_like(J_pose), np.zeros_like(J_pt)
    h = 1e-6
    for a in range(6):
        d = np.zeros(6)
        d[a] = h
        res = []
        for sgn in (1.0, -1.0):
            R2 = np.array([so3_exp(sgn * d[:3]) @ Rk for Rk in R])
            res.append(ba._project(R2, t + sgn * d[3:], X, pb)[2])
        num_pose[:, :, a] = (res[0] - res[1]) / (2 * h)  # every pose moved: each obs sees one
    for a in range(3):
        d = np.zeros(3)
        d[a] = h
        res = [ba._project(R, t, X + sgn * d, pb)[2] for sgn in (1.0, -1.0)]
        num_pt[:, :, a] = (res[0] - res[1]) / (2 * h)
    scale = np.abs(J_pose).max()
    np.testing.assert_allclose(J_pose, num_pose, atol=1e-5 * scale)
    np.testing.assert_allclose(J_pt, num_pt, atol=1e-5 * np.abs(J_pt).max())
    # the same rotated points as one batched product
    np.testing.assert_allclose(RX, np.einsum("mij,mj->mi", R[pb.obs_kf], X[pb.obs_pt]),
                               atol=1e-12)


def test_ba_symmetric_inverse_and_repeated_observations() -> None:
    rng = np.random.default_rng(4)
    A = rng.normal(size=(50, 3, 4))
    V = A @ np.swapaxes(A, 1, 2)
    V[0] += 1e12 * np.eye(3)  # a held point's block
    np.testing.assert_allclose(ba._inv_sym3(V), np.linalg.inv(V), rtol=1e-9, atol=1e-20)
    # observations in any order, one of them repeated: the summed (not scattered) W blocks
    pb, _, _ = _ba_problem(1)
    ref = ba.solve(pb, 8)
    order = rng.permutation(len(pb.obs_kf))
    shuffled = dataclasses.replace(pb, obs_kf=pb.obs_kf[order], obs_pt=pb.obs_pt[order],
                                   obs_uv=pb.obs_uv[order])
    res = ba.solve(shuffled, 8)
    np.testing.assert_allclose(res.t_CV, ref.t_CV, atol=1e-9)
    np.testing.assert_allclose(res.points, ref.points, atol=1e-9)
    free = np.nonzero(~pb.fixed[pb.obs_kf])[0][0]
    twice = dataclasses.replace(pb, obs_kf=np.r_[pb.obs_kf, pb.obs_kf[free]],
                                obs_pt=np.r_[pb.obs_pt, pb.obs_pt[free]],
                                obs_uv=np.vstack([pb.obs_uv, pb.obs_uv[free]]))
    dup = ba.solve(twice, 8)
    assert np.median(dup.errors) < 0.5
    assert not np.allclose(dup.points, ref.points, atol=1e-9)  # the repeat counted twice
    np.testing.assert_allclose(dup.t_CV, ref.t_CV, atol=0.01)


def test_camera_model_undistorts_what_opencv_distorts() -> None:
    import cv2

    K = np.array([[458.0, 0, 367], [0, 457.0, 248], [0, 0, 1]])
    d = np.array([-0.28, 0.074, 0.0002, 0.00002])
    cam = CameraModel(K, 752, 480, d)
    rays = np.array([[0.1, -0.2, 1.0], [-0.3, 0.25, 1.0], [0.0, 0.0, 1.0]])
    raw, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)
    ideal = cam.undistort(raw.reshape(-1, 2))
    np.testing.assert_allclose(ideal, cam.project(rays), atol=1e-3)
    with pytest.raises(DataError, match="resolution"):
        CameraModel(K, 0, 480)


def test_gyro_integrator_gives_the_camera_rotation_between_frames() -> None:
    g = GyroIntegrator()
    w = np.array([0.0, 0.0, 0.5])  # rad/s about IMU z
    for k in range(201):
        g.add(k * 5_000_000, w)
    R = g.rotation(100_000_000, 600_000_000)
    assert R is not None
    np.testing.assert_allclose(R, so3_exp(w * 0.5), atol=1e-9)
    assert g.rotation(0, 5_000_000_000) is None  # not covered
    R_IC = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    R_CC = camera_rotation_prior(R, R_IC)
    np.testing.assert_allclose(R_CC, so3_exp(R_IC.T @ w * 0.5), atol=1e-9)


def test_multi_view_points_get_every_keyframe_view(drive: EurocDataset) -> None:
    """With multi_view_points, new points carry the views their track had before parallax."""
    from collections import Counter

    def views(opts: VoOptions) -> tuple[float, list[VoResult]]:
        vo = VisualOdometry(CameraModel.from_config(drive.camera), opts)
        res = [vo.process(drive.image(k), t) for k, t in enumerate(drive.frame_ns)]
        seen = Counter(p for kf in vo._map.kfs for p in kf.obs)
        return float(np.mean(list(seen.values()))), res

    two_view, _ = views(VoOptions())
    multi, res = views(VoOptions(multi_view_points=True, triangulation_min_angle_deg=1.5))
    first = next(k for k, r in enumerate(res) if r.state is VoState.TRACKING)
    assert all(r.state is VoState.TRACKING for r in res[first:])
    assert multi > two_view  # more views per point in the BA window


def test_the_local_ba_runs_at_every_nth_keyframe(drive: EurocDataset) -> None:
    """
    ``ba_every_keyframes``: the window's BA at every n-th keyframe (ids divisible by n) only.

    Every keyframe from the third on has a BA with 1; about half of them with 2, the drive
    still tracked to its end in one map.
    """
    from vio_ros.core.options import OptionsError

    runs = {}
    for n in (1, 2):
        vo = VisualOdometry(CameraModel.from_config(drive.camera), VoOptions(ba_every_keyframes=n))
        res = run_vo(drive, vo=vo)
        first = next(k for k, r in enumerate(res) if r.state is VoState.TRACKING)
        assert all(r.state is VoState.TRACKING for r in res[first:]) and vo.map_id == 0
        runs[n] = (vo.stats.keyframes, vo.stats.ba_runs)
    kf1, ba1 = runs[1]
    kf2, ba2 = runs[2]
    assert kf1 > 20 and ba1 >= kf1 - 3  # the window needs 3 keyframes
    assert abs(ba2 - kf2 / 2) <= 2
    with pytest.raises(OptionsError, match="ba_every_keyframes"):
        VoOptions(ba_every_keyframes=0).validate()


def test_ba_holds_fixed_points_and_still_refines_the_poses() -> None:
    pb, t_true, X_true = _ba_problem(2)
    held = np.zeros(len(pb.points), dtype=bool)
    held[::3] = True
    pb.points[held] = X_true[held]
    pb.fixed_points = held
    res = ba.solve(pb, 15)
    np.testing.assert_array_equal(res.points[held], X_true[held])
    assert not np.allclose(res.points[~held], pb.points[~held])
    np.testing.assert_allclose(res.t_CV, t_true, atol=0.03)
    assert np.median(res.errors) < 0.5


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def test_ba_rotation_priors_pull_the_window_to_the_gyro() -> None:
    """Weighted rotation priors move the free poses' relative rotations to the measured ones."""
    pb, _, _ = _ba_problem(1)
    rng = np.random.default_rng(5)
    i, j = np.arange(4), np.arange(1, 5)
    # "gyro" rotations 0.5-0.9 deg away from the images' (the first pair: both poses fixed)
    G = np.array([so3_exp(rng.normal(0, 0.01, 3)) @ pb.R_CV[a] @ pb.R_CV[b].T
                  for a, b in zip(i, j)])

    def solved(w: float) -> tuple[list[float], ba.BaResult]:
        res = ba.solve(dataclasses.replace(pb, rot_priors=ba.RotationPriors(
            i, j, G, np.full(4, w))), 60)
        return [_angle_deg(res.R_CV[a] @ res.R_CV[b].T @ g.T) for a, b, g in zip(i, j, G)], res

    free, plain = solved(0.0)
    ref = ba.solve(pb, 60)
    np.testing.assert_allclose(plain.R_CV, ref.R_CV, atol=1e-12)  # weight 0 = no priors
    held, res = solved(1e9)
    assert min(free[1:]) > 0.3  # the images alone disagree with the priors
    assert max(held[1:]) < 0.01  # a heavy prior wins
    assert held[0] == pytest.approx(free[0])  # two fixed poses do not move
    assert 0.3 < np.median(res.errors) < 3.0  # at the images' expense
    mid, _ = solved(1e6)  # one pixel per mrad: in between
    assert all(h < m < f for h, m, f in zip(held[1:], mid[1:], free[1:]))


def test_ba_rotation_prior_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    R = np.array([so3_exp(rng.normal(0, 0.5, 3)) for _ in range(2)])
    pr = ba.RotationPriors(np.array([0]), np.array([1]),
                           np.array([so3_exp(rng.normal(0, 0.2, 3)) @ R[0] @ R[1].T]), np.ones(1))
    _, r, J_i, J_j = ba._prior_terms(R, pr)
    for k, J in ((0, J_i[0]), (1, J_j[0])):
        num = np.zeros((3, 3))
        for a in range(3):
            d = np.zeros(3)
            d[a] = 1e-6
            Rp, Rm = R.copy(), R.copy()
            Rp[k], Rm[k] = so3_exp(d) @ R[k], so3_exp(-d) @ R[k]
            num[:, a] = (ba._prior_terms(Rp, pr)[1][0] - ba._prior_terms(Rm, pr)[1][0]) / 2e-6
        np.testing.assert_allclose(J, num, atol=2e-4)  # J_l^-1 to second order; |r| ~ 0.35 rad
    assert np.linalg.norm(r[0]) > 0.1


def _truth_gyro(ds: EurocDataset, bias_C: np.ndarray, sigma: float) -> list[GyroRotation | None]:
    """Each frame's camera rotation from the previous one, from the truth, with a bias [rad/s]."""
    assert ds.gt is not None
    t = np.asarray(ds.frame_ns)
    R_WC = quats_to_rots(ds.gt.interpolate(t).q) @ ds.camera.T_BS[:3, :3]
    out: list[GyroRotation | None] = [None]
    for k in range(1, len(t)):
        dt = (t[k] - t[k - 1]) * 1e-9
        out.append(GyroRotation(R_WC[k - 1].T @ R_WC[k] @ so3_exp(bias_C * dt), sigma))
    return out


def test_vo_holds_its_rotation_to_the_gyro_with_ba_priors(drive: EurocDataset) -> None:
    """
    Hold the VO's rotation to the gyro's with the local BA's rotation priors.

    With ``ba_gyro_prior`` each keyframe carries the chained gyro rotation from the previous one
    and the local BA follows it: exact rotations keep the VO's rotation right; a biased gyro
    (0.02 rad/s, trusted to 1e-5 rad) turns the VO's by about that bias over the drive.
    """
    cam = CameraModel.from_config(drive.camera)
    t = np.asarray(drive.frame_ns)
    R_WC = quats_to_rots(drive.gt.interpolate(t).q) @ drive.camera.T_BS[:3, :3]  # type: ignore

    def run(gyro: list[GyroRotation | None], opts: VoOptions) -> tuple[VisualOdometry, float,
                                                                       list[VoResult]]:
        vo = VisualOdometry(cam, opts)
        res = [vo.process(drive.image(k), int(t[k]), gyro=g) for k, g in enumerate(gyro)]
        first = next(k for k, r in enumerate(res) if r.state is VoState.TRACKING)
        assert all(r.state is VoState.TRACKING for r in res[first:])
        R_a, R_b = res[first].T_VC[:3, :3], res[-1].T_VC[:3, :3]  # type: ignore[index]
        err = _angle_deg((R_a.T @ R_b) @ (R_WC[first].T @ R_WC[-1]).T)
        return vo, err, res

    on = VoOptions(ba_gyro_prior=True, ba_gyro_prior_min_sigma_rad=1e-5)
    vo, exact, res = run(_truth_gyro(drive, np.zeros(3), 1e-5), on)
    kfs = vo._map.kfs
    with_prior = [k for k in kfs if k.R_gyro is not None]
    assert len(with_prior) == len(kfs)  # every one in the window (the map's first has left)
    ids = [k.id for k in kfs]
    assert [k.gyro_ref for k in kfs[1:]] == ids[:-1]  # each from the keyframe before
    for k, ref in zip(kfs[1:], kfs[:-1]):  # the chained rotation is the camera's from there
        assert _angle_deg(ref.R_CV @ k.R_CV.T @ k.R_gyro.T) < 0.05  # type: ignore[union-attr]
        assert k.gyro_sigma_rad > 0
    _, plain, _ = run([None] * len(t), VoOptions(ba_gyro_prior=False))
    assert exact < 0.3 and exact <= plain + 0.05
    duration = (t[-1] - t[next(k for k, r in enumerate(res) if r.state is VoState.TRACKING)]) \
        * 1e-9
    _, biased, _ = run(_truth_gyro(drive, np.array([0.02, 0.0, 0.0]), 1e-5), on)
    assert biased > 0.5 * np.degrees(0.02 * duration)  # followed the gyro, not the images
    # a frame without a gyro rotation breaks the chain: that keyframe gets no prior
    gaps = _truth_gyro(drive, np.zeros(3), 1e-5)
    gap = len(t) // 2
    gaps[gap] = None
    vo_gap = VisualOdometry(cam, on)
    new_kfs = []
    for n, g in enumerate(gaps):
        last = vo_gap._map.kfs[-1].id if vo_gap._map.kfs else None
        vo_gap.process(drive.image(n), int(t[n]), gyro=g)
        if n >= gap and vo_gap._map.kfs[-1].id != last:
            new_kfs.append(vo_gap._map.kfs[-1])
    assert len(new_kfs) >= 2
    assert new_kfs[0].R_gyro is None and new_kfs[1].R_gyro is not None
    # without the option the keyframes carry none
    vo_off, _, _ = run(_truth_gyro(drive, np.zeros(3), 1e-5), VoOptions(ba_gyro_prior=False))
    assert all(k.R_gyro is None for k in vo_off._map.kfs)


def test_bias_free_rotation_removes_the_filters_gyro_bias() -> None:
    w, b = np.array([0.1, -0.3, 0.5]), np.array([0.01, 0.02, -0.03])
    g = GyroIntegrator()
    for k in range(21):
        g.add(k * 5_000_000, w + b)  # the raw gyro: rate plus bias
    R_II = g.rotation(0, 100_000_000)
    assert R_II is not None
    R_IC = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    out = bias_free_rotation(R_II, 0.1, (b, 0.002), 1e-4, R_IC)
    truth = R_IC.T @ so3_exp(w * 0.1) @ R_IC
    # R_II Exp(-b dt) to first order: the commutator's 0.5 |w| |b| dt^2 is 0.006 deg here
    assert _angle_deg(out.R_prev_cur @ truth.T) < 0.01
    assert _angle_deg(camera_rotation_prior(R_II, R_IC) @ truth.T) > 0.2  # the raw one is off
    assert out.sigma_rad == pytest.approx(0.002 * 0.1 + 1e-4 * np.sqrt(0.1))


def test_map_points_found_again_close_a_retraced_loop(drive: EurocDataset) -> None:
    """Drive the rendered road forward and back: reused points bring the VO back to its start."""
    n = len(drive.frame_ns)
    order = list(range(n)) + list(range(n - 1, -1, -1))

    def loop(reuse: bool) -> tuple[float, float, int]:
        vo = VisualOdometry(CameraModel.from_config(drive.camera),
                            VoOptions(reuse_map_points=reuse))
        res = [vo.process(drive.image(k), 1000 + i * 50_000_000) for i, k in enumerate(order)]
        tracked = [i for i, r in enumerate(res) if r.state is VoState.TRACKING]
        assert {res[i].map_id for i in tracked} == {0}  # one map, no re-initialisation
        first = tracked[0]
        back = next(i for i in tracked if i > n and order[i] == order[first])
        p = {i: np.asarray(res[i].T_VC)[:3, 3] for i in tracked}
        span = max(float(np.linalg.norm(p[i] - p[first])) for i in tracked)
        return float(np.linalg.norm(p[back] - p[first])), span, vo.stats.revived_points

    err_off, span, revived_off = loop(False)
    err_on, _, revived_on = loop(True)
    assert revived_off == 0 and revived_on > 100
    assert span > 20.0  # tens of VO units driven away and back
    assert err_on < 0.1 and err_on < 0.15 * err_off  # measured 0.045 vs 0.79


def _street_points(rng: np.random.Generator, height: float, n_road: int = 60) -> np.ndarray:
    """
    Return points of a street in a forward camera's frame (y down), (N, 3).

    The VO unit puts the camera ``height`` above the road: a road 1.6 m below (near: 3-20 m
    ahead; far and noisy: 30-60 m), two facades 8 m aside.
    """
    near, far = n_road * 2 // 3, n_road - n_road * 2 // 3
    road = np.column_stack([rng.uniform(-6, 6, n_road), np.full(n_road, 1.6),
                            np.concatenate([rng.uniform(3, 20, near), rng.uniform(30, 60, far)])])
    road[:, 1] += rng.normal(0, 0.006, n_road)  # triangulation noise
    road[near:, 1] += rng.normal(0, 0.3, far)  # far: much noisier
    walls = np.vstack([np.column_stack([np.full(80, side), rng.uniform(-8, 1.6, 80),
                                        rng.uniform(3, 40, 80)]) for side in (-8.0, 8.0)])
    return np.vstack([road, walls]) * (height / 1.6)


def test_ground_plane_fit_finds_the_road_not_the_facades() -> None:
    from vio_ros.core.vo.ground import fit_ground_plane

    rng = np.random.default_rng(3)
    down = np.array([0.0, 1.0, 0.0])
    for h in (0.3, 1.6, 5.0):  # any VO unit
        pts = _street_points(rng, h)
        pl = fit_ground_plane(pts, down, 10.0, 0.03, 15, seed=1)
        assert pl is not None and abs(pl.height / h - 1) < 0.01
        assert 38 <= pl.inliers <= 45 and float(pl.normal_C @ down) > 0.999  # the near road
    # facades alone (no road): no plane; a road tilted beyond the limit: none either
    assert fit_ground_plane(_street_points(rng, 1.6, n_road=0), down, 10.0, 0.03, 15) is None
    tilt = so3_exp(np.array([np.radians(20.0), 0.0, 0.0]))
    assert fit_ground_plane(_street_points(rng, 1.6)[:60] @ tilt.T, down, 10.0, 0.03, 15) is None


def test_ground_scale_holds_the_reference_height() -> None:
    from vio_ros.core.vo.ground import GroundPlane, GroundScale

    g = GroundScale(reference_keyframes=3, gain=0.5, max_step=0.02)
    n = np.array([0.0, 1.0, 0.0])
    assert [g.factor(GroundPlane(n, h, 50, 0.0)) for h in (1.0, 1.2, 1.1)] == [1.0] * 3
    assert g.reference == pytest.approx(1.1)
    assert g.factor(None) == 1.0
    assert g.factor(GroundPlane(n, 1.1 / 1.0004, 50, 0.0)) == pytest.approx(1.0002, rel=1e-6)
    assert g.factor(GroundPlane(n, 2.0, 50, 0.0)) == 1.0 and g.ignored == 1  # not the road
    # the median of the last fits kept (1.0996 and 1.0) asks for 2.4 %: clipped to 2 %
    assert g.factor(GroundPlane(n, 1.0, 50, 0.0)) == pytest.approx(1.02)
    # the median of the last three: 1.1, 1.1 and then 1.0 still read 1.1 (no correction)
    g.factor(GroundPlane(n, 1.1, 50, 0.0))
    g.factor(GroundPlane(n, 1.1, 50, 0.0))
    assert g.factor(GroundPlane(n, 1.0, 50, 0.0)) == pytest.approx(1.0)
    # the reference is the median of the first fits, not the last of them
    g2 = GroundScale(reference_keyframes=3, gain=0.5, max_step=0.02)
    for h in (1.2, 1.0, 1.3):
        g2.factor(GroundPlane(n, h, 50, 0.0))
    assert g2.reference == pytest.approx(1.2)


def test_ground_scale_undoes_a_jump_of_the_maps_unit(drive: EurocDataset) -> None:
    """Scale the VO's map by 1.1 mid-drive: with ground_scale the unit returns, without not."""
    def units(on: bool) -> tuple[float, float, int]:
        # a fast gain, so the 12 s drive shows the return (config/malaga.yaml: 0.05)
        options = VoOptions(ground_scale=on, ground_gain=0.2)
        vo = VisualOdometry(CameraModel.from_config(drive.camera), options)
        res: list[VoResult] = []
        jumped = -1
        for k in range(len(drive.frame_ns)):
            res.append(vo.process(drive.image(k), drive.frame_ns[k]))
            if jumped < 0 and res[-1].keyframe and vo.stats.keyframes >= 14:
                jumped = k  # the whole map grows by 10 % about the camera: the unit jumps
                c = -vo._R_CV.T @ vo._t_CV
                vo._map.points = {i: c + 1.1 * (X - c) for i, X in vo._map.points.items()}
                for kf in vo._map.kfs:
                    kf.t_CV = -kf.R_CV @ (c + 1.1 * (-kf.R_CV.T @ kf.t_CV - c))
                vo._t_CV = -vo._R_CV @ c
                vo._vel = None
        assert jumped > 0 and all(r.state is VoState.TRACKING for r in res[jumped:])
        t = np.array([r.t_ns for r in res])
        p = np.array([r.T_VC[:3, 3] if r.T_VC is not None else np.full(3, np.nan) for r in res])
        g = camera_truth(drive, t)

        def unit(sel: slice) -> float:
            return float(np.sum(np.linalg.norm(np.diff(p[sel], axis=0), axis=1))
                         / np.sum(np.linalg.norm(np.diff(g[sel], axis=0), axis=1)))

        return unit(slice(jumped - 40, jumped)), unit(slice(-40, None)), vo.stats.ground_fits

    before_off, after_off, fits_off = units(False)
    before_on, after_on, fits_on = units(True)
    assert fits_off == 0 and fits_on > 10
    assert after_off / before_off > 1.06  # the jump stays (measured 1.081; 0.996 with it)
    assert abs(after_on / before_on - 1.0) < 0.03  # ground_scale took it back


def _blurred_texture(seed: int, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    small = (rng.random((shape[0] // 6, shape[1] // 6)) * 255).astype(np.uint8)
    big = cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.asarray(cv2.GaussianBlur(big, (0, 0), 1.2), np.uint8)


@pytest.mark.parametrize("back_levels", [1, 3])
def test_forward_backward_check_drops_tracks_an_occluder_took(back_levels: int) -> None:
    # the scene moves (+6, +3) px; an object with its own texture covers part of the image.
    # Tracks there must go (the check, with the shipped backward levels and with all of
    # them; VINS-Fusion tracks back over 2 levels), tracks elsewhere stay on the true motion
    import dataclasses

    from vio_ros.core.vo.tracker import KltTracker

    H, W = 240, 320
    big = _blurred_texture(1, (H + 40, W + 40))
    img0, img1 = big[20:20 + H, 20:20 + W].copy(), big[17:17 + H, 14:14 + W].copy()
    img1[60:180, 180:300] = _blurred_texture(2, (120, 120))
    grid = np.stack(np.meshgrid(np.arange(30, 290, 10), np.arange(30, 210, 10)), -1)
    g = grid.reshape(-1, 2).astype(np.float32)
    dest = g + [6.0, 3.0]
    covered = (dest[:, 0] >= 180) & (dest[:, 1] >= 60) & (dest[:, 1] < 180)
    far = (dest[:, 0] < 180 - 15) | (dest[:, 1] < 60 - 15) | (dest[:, 1] >= 180 + 15)
    kept = {}
    for fb in (1.0, 0.0):
        klt = KltTracker(dataclasses.replace(VoOptions(), klt_back_levels=back_levels,
                                             klt_max_fb_error_px=fb))
        nxt, kept[fb] = klt.track(img0, img1, g.copy(), g.copy())
        on_far = far & kept[fb]
        assert np.abs(nxt[on_far] - dest[on_far]).max() < 0.05
    assert kept[0.0][covered].all()  # without the check every covered track stays
    assert kept[1.0][covered].mean() < 0.35, kept[1.0][covered].mean()
    assert kept[1.0][far].all()


def test_local_map_retires_unseen_points_and_finds_them_again() -> None:
    from vio_ros.core.vo.local_map import LocalMap
    from vio_ros.core.vo.tracks import Keyframe

    rng = np.random.default_rng(5)
    opts = VoOptions(reuse_map_points=True, reuse_min_views=2, reuse_max_points=3)
    lm = LocalMap(opts)
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    cam = CameraModel(K, 640, 480, np.zeros(4), "radtan")
    X = np.column_stack([rng.uniform(-2, 2, 5), rng.uniform(-1, 1, 5), rng.uniform(4, 8, 5)])
    desc = rng.integers(0, 256, (5, 32), dtype=np.uint8)
    pids = [lm.add_point(x, d) for x, d in zip(X, desc)]
    lm.push_keyframe(Keyframe(lm.new_keyframe_id(), np.eye(3), np.zeros(3)))
    for p in pids[:4]:
        lm.views[p] = 2  # seen by two keyframes of a window: worth keeping
    lm.cull(live={pids[0]})  # one still tracked; none seen by the keyframe
    assert set(lm.points) == {pids[0]}
    assert list(lm.retired) == pids[1:4]  # the fifth was seen once only: deleted
    lm.retired[pids[4]] = (X[4], desc[4], 0)
    lm.cull(live={pids[0]})
    assert list(lm.retired) == pids[2:5]  # at most reuse_max_points, the oldest dropped
    # the next keyframe sees them again: features at their pixels, two with their descriptors
    lm.push_keyframe(Keyframe(lm.new_keyframe_id(), np.eye(3), np.zeros(3)))
    in_view, uv = lm.retired_in_view(cam)
    assert list(in_view) == pids[2:5]
    kp_desc = desc[2:5].copy()
    kp_desc[1] = ~kp_desc[1]  # the middle point's feature looks different: no match
    pairs = lm.match_retired(in_view, uv, uv + 0.5, kp_desc)
    assert sorted(pairs) == [(0, pids[2]), (2, pids[4])]
    assert set(lm.points) == {pids[0], pids[2], pids[4]} and lm.anchored == {pids[2], pids[4]}
    assert list(lm.retired) == [pids[3]]
    assert np.allclose(lm.kfs[-1].obs[pids[2]], uv[0] + 0.5)


def test_retired_points_behave_as_an_ordered_dict() -> None:
    """The column store keeps the dict it replaced: order, values, pops, caps, compaction."""
    from vio_ros.core.vo.retired import RetiredPoints

    rng = np.random.default_rng(11)
    store = RetiredPoints()
    ref: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
    next_id = 0
    for step in range(3000):
        op = rng.random()
        if op < 0.55 or not ref:
            X, d = rng.normal(size=3), rng.integers(0, 256, 32, dtype=np.uint8)
            store[next_id] = (X, d, step)
            ref[next_id] = (X, d, step)
            next_id += 1
        elif op < 0.8:
            pid = list(ref)[int(rng.integers(len(ref)))]
            got, want = store.pop(pid), ref.pop(pid)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
            assert got[2] == want[2]
        else:
            assert store.pop_oldest() == next(iter(ref))
            del ref[next(iter(ref))]
        assert len(store) == len(ref) and bool(store) == bool(ref)
    assert list(store) == list(ref)
    ids, X, kf = store.columns()
    assert ids.tolist() == list(ref)
    assert np.array_equal(X, np.array([v[0] for v in ref.values()]))
    assert kf.tolist() == [v[2] for v in ref.values()]
    pick = ids[::3]
    assert np.array_equal(store.descriptors(pick), np.array([ref[int(p)][1] for p in pick]))
    store.clear()
    assert len(store) == 0 and list(store) == [] and len(store.columns()[0]) == 0


def test_match_retired_takes_the_clearly_best_feature_only() -> None:
    """Ratio test: a point with two near-equal candidates stays retired; a clear best wins."""
    from vio_ros.core.vo.local_map import LocalMap
    from vio_ros.core.vo.tracks import Keyframe

    rng = np.random.default_rng(3)
    lm = LocalMap(VoOptions(reuse_map_points=True, reuse_radius_px=5.0))
    lm.push_keyframe(Keyframe(lm.new_keyframe_id(), np.eye(3), np.zeros(3)))
    ref = rng.integers(0, 256, (2, 32), dtype=np.uint8)
    lm.retired[7] = (np.array([0.0, 0, 5]), ref[0], 0)
    lm.retired[9] = (np.array([1.0, 0, 5]), ref[1], 0)

    def flip(d: np.ndarray, bits: int) -> np.ndarray:
        out = np.unpackbits(d.copy())
        out[:bits] ^= 1
        return np.packbits(out)

    uv = np.array([[100.0, 100.0], [300.0, 100.0]])
    kp_uv = np.array([[101.0, 100.0], [99.0, 101.0], [301.0, 100.0], [300.0, 102.0]])
    # point 7: candidates 10 and 11 bits away (ambiguous); point 9: 12 and 40 bits away
    kp_desc = np.array([flip(ref[0], 10), flip(ref[0], 11), flip(ref[1], 40), flip(ref[1], 12)])
    pairs = lm.match_retired(np.array([7, 9]), uv, kp_uv, kp_desc)
    assert pairs == [(3, 9)]
    assert list(lm.retired) == [7] and 9 in lm.points and lm.anchored == {9}


def test_helper_threads_give_the_same_poses(drive: EurocDataset) -> None:
    """
    Give every pose the same with the helper threads as without.

    They (a keyframe's FAST corners, an initialisation's later estimators side by side) change
    when the work runs, not its result.
    """
    frames = list(range(30, 100))  # the start of the motion: an initialisation, keyframes
    on = run_vo(drive, frames)
    off = run_vo(drive, frames, vo=VisualOdometry(CameraModel.from_config(drive.camera),
                                                  VoOptions(helper_threads=False)))
    assert sum(r.keyframe for r in on) >= 5
    assert [r.state for r in on] == [r.state for r in off]
    assert any(r.T_VC is not None for r in on)
    for a, b in zip(on, off):
        assert (a.T_VC is None) == (b.T_VC is None)
        if a.T_VC is not None:
            np.testing.assert_array_equal(a.T_VC, b.T_VC)


def test_ba_cost_tolerance_stops_once_a_step_gains_little() -> None:
    """A loose tolerance stops after fewer steps, at a cost within its fraction of the full one."""
    pb, _, _ = _ba_problem(2)
    full = ba.solve(pb, 15, cost_tolerance=1e-9)
    short = ba.solve(pb, 15, cost_tolerance=1e-2)
    assert short.evaluations < full.evaluations
    sq_full = float(np.sum(np.minimum(full.errors, 1.5) ** 2))
    sq_short = float(np.sum(np.minimum(short.errors, 1.5) ** 2))
    assert sq_full <= sq_short < 1.1 * sq_full


def test_keyframe_when_few_mapped_tracks_are_left() -> None:
    """Below ``keyframe_min_mapped`` mapped tracks a keyframe comes, whatever the ratio says."""
    cam = CameraModel(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), 640, 480)
    for min_mapped, expected in ((50, True), (40, False)):
        vo = VisualOdometry(cam, VoOptions(keyframe_min_mapped=min_mapped))
        vo._frames_since_kf, vo._kf_mapped = 1, 60
        assert vo._need_keyframe(45) is expected  # 45 of 60: above the ratio's 0.5
        assert vo._need_keyframe(29) is True  # below the ratio


def test_a_lost_map_is_not_looked_for_after_relocalize_max_s(drive: EurocDataset) -> None:
    """The same 0.4 s gap with relocalize_max_s 0.2 s: the lost map is given up, a new one made."""
    n = len(drive.frame_ns)
    gap = set(range(n // 2, n // 2 + 8))
    vo = VisualOdometry(CameraModel.from_config(drive.camera), VoOptions(relocalize_max_s=0.2))
    res = run_vo(drive, blank=gap, vo=vo)
    tracked = [r for r in res[max(gap) + 1:] if r.state is VoState.TRACKING]
    assert tracked and {r.map_id for r in tracked} == {1}
    assert vo.stats.relocalizations == 0 and vo.stats.reinitializations == 1


def test_keyframe_after_keyframe_max_frames() -> None:
    """With enough tracks and no parallax, a keyframe still comes every keyframe_max_frames."""
    cam = CameraModel(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), 640, 480)
    vo = VisualOdometry(cam, VoOptions(keyframe_max_frames=15))
    vo._kf_mapped = 60
    for since, expected in ((14, False), (15, True)):
        vo._frames_since_kf = since
        assert vo._need_keyframe(60) is expected


def test_pose_covariance_is_the_reprojection_information_in_p_vc_and_theta_v() -> None:
    """(p_VC, theta in V) covariance = inflation x (J^T J / sigma^2)^-1, J by finite differences."""
    K = np.array([[500.0, 0, 320], [0, 520.0, 240], [0, 0, 1]])
    cam = CameraModel(K, 640, 480)
    o = VoOptions(pixel_sigma=0.7, covariance_inflation=3.0)
    vo = VisualOdometry(cam, o)
    rng = np.random.default_rng(4)
    R_VC0, p_VC0 = so3_exp(np.array([0.1, -0.3, 0.2])), np.array([2.0, -1.0, 0.5])
    X = p_VC0 + rng.uniform([-4, -3, 4], [4, 3, 12], (40, 3)) @ R_VC0.T  # in front, in V

    def project(params: np.ndarray) -> np.ndarray:
        R_VC = so3_exp(params[3:]) @ R_VC0
        p_C = (X - (p_VC0 + params[:3])) @ R_VC  # R_CV (X - p_VC)
        return (p_C[:, :2] / p_C[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]).ravel()

    J = np.zeros((80, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-6
        J[:, i] = (project(d) - project(-d)) / 2e-6
    expected = np.linalg.inv(J.T @ J / o.pixel_sigma**2) * o.covariance_inflation
    vo._R_CV, vo._t_CV = R_VC0.T, -R_VC0.T @ p_VC0
    uv = project(np.zeros(6)).reshape(-1, 2)
    np.testing.assert_allclose(vo._pose_covariance(X, uv), expected, rtol=1e-4,
                               atol=1e-6 * np.max(np.abs(expected)))


def test_cull_keeps_what_a_window_keyframe_sees_and_revives_only_old_retirees() -> None:
    """A point no track follows but a window keyframe sees stays; reuse_min_keyframes holds."""
    from vio_ros.core.vo.local_map import LocalMap
    from vio_ros.core.vo.tracks import Keyframe

    opts = VoOptions(reuse_map_points=True, reuse_min_views=1, reuse_min_keyframes=3)
    lm = LocalMap(opts)
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    cam = CameraModel(K, 640, 480, np.zeros(4), "radtan")
    desc = np.zeros(32, np.uint8)
    seen, gone = lm.add_point(np.array([0.0, 0.0, 5.0]), desc), lm.add_point(
        np.array([0.5, 0.0, 5.0]), desc)
    kf = Keyframe(lm.new_keyframe_id(), np.eye(3), np.zeros(3))
    kf.obs[seen] = np.array([320.0, 240.0])
    lm.push_keyframe(kf)
    lm.views[gone] = 1
    lm.cull(live=set())
    assert set(lm.points) == {seen} and list(lm.retired) == [gone]
    for ahead, expected in ((2, []), (3, [gone])):  # keyframes since it was retired
        while lm.kfs[-1].id < kf.id + ahead:
            lm.push_keyframe(Keyframe(lm.new_keyframe_id(), np.eye(3), np.zeros(3)))
        assert list(lm.retired_in_view(cam)[0]) == expected


def test_a_feature_revives_one_retired_point_at_most() -> None:
    """Two retired points near one feature: the closer descriptor takes it, the other waits."""
    from vio_ros.core.vo.local_map import LocalMap
    from vio_ros.core.vo.tracks import Keyframe

    lm = LocalMap(VoOptions(reuse_map_points=True, reuse_radius_px=20.0))
    lm.push_keyframe(Keyframe(lm.new_keyframe_id(), np.eye(3), np.zeros(3)))
    d = np.random.default_rng(2).integers(0, 256, 32, dtype=np.uint8)
    near = d.copy()
    near[0] ^= 0b111  # 3 bits off
    lm.retired[7] = (np.array([0.0, 0.0, 5.0]), near, 0)
    lm.retired[8] = (np.array([0.01, 0.0, 5.0]), d, 0)
    uv = np.array([[320.0, 240.0], [321.0, 240.0]])
    pairs = lm.match_retired(np.array([7, 8]), uv, np.array([[320.5, 240.0]]), d[None, :])
    assert pairs == [(0, 8)] and list(lm.retired) == [7]


def test_the_ba_window_keeps_the_newest_ba_window_keyframes() -> None:
    from vio_ros.core.vo.local_map import LocalMap
    from vio_ros.core.vo.tracks import Keyframe

    lm = LocalMap(VoOptions(ba_window=4))
    for _ in range(7):
        lm.push_keyframe(Keyframe(lm.new_keyframe_id(), np.eye(3), np.zeros(3)))
    assert [k.id for k in lm.kfs] == [3, 4, 5, 6]


def test_unique_ints_is_numpys_unique() -> None:
    from vio_ros.core.vo.arrays import unique_ints

    rng = np.random.default_rng(3)
    for a in (rng.integers(-5, 3000, 2000), rng.integers(0, 4, 50), np.zeros(0, np.int64),
              np.array([7]), np.full(9, 2)):
        want, counts = np.unique(a, return_counts=True)
        got = unique_ints(a)
        got_v, got_c = unique_ints(a, return_counts=True)
        assert got.dtype == want.dtype and np.array_equal(got, want)
        assert np.array_equal(got_v, want) and np.array_equal(got_c, counts)


def _descriptors_one_by_one(orb: object, image: np.ndarray, raw: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Compute ORB descriptors with one key point per pixel carrying its index (the reference)."""
    import cv2

    kps = [cv2.KeyPoint(float(x), float(y), 31.0, -1, 0, 0, i) for i, (x, y) in enumerate(raw)]
    out, desc = orb.compute(image, kps)  # type: ignore[attr-defined]
    if desc is None or not out:
        return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
    return np.array([k.class_id for k in out], dtype=np.int64), desc


def test_descriptors_at_match_one_key_point_per_pixel_also_at_the_border() -> None:
    import cv2

    from vio_ros.core.vo import features

    orb = cv2.ORB.create(nlevels=1)
    rng = np.random.default_rng(0)
    image = np.asarray(cv2.GaussianBlur((rng.random((370, 1226)) * 255).astype(np.uint8),
                                        (5, 5), 1.5), dtype=np.uint8)
    size = np.array([1226.0, 370.0])
    border = 0
    for _ in range(50):
        pts = np.concatenate([rng.random((40, 2)) * size, 29 + rng.random((15, 2)) * 4,
                              size - 34 + rng.random((15, 2)) * 5]).astype(np.float32)
        rng.shuffle(pts)
        got = features.descriptors_at(orb, image, pts)
        want = _descriptors_one_by_one(orb, image, pts)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        border += len(pts) - len(want[0])
    assert border > 100  # the border band was exercised: ORB left those pixels out
    empty = features.descriptors_at(orb, image, np.zeros((0, 2), np.float32))
    assert empty[0].shape == (0,) and empty[1].shape == (0, 32)
