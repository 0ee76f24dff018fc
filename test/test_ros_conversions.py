"""ROS message conversions: stamps, IMU, images of every supported encoding, VO poses, odometry."""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import CompressedImage, Image, Imu

from vio_ros.core.geometry import quat_exp, quat_to_rot
from vio_ros.ros import conversions as cv


def test_stamp_round_trip() -> None:
    for t in (0, 1, 999_999_999, 1_403_715_523_912_140_000):
        assert cv.stamp_to_ns(cv.ns_to_stamp(t)) == t


def test_imu_conversion_and_bad_values() -> None:
    msg = Imu()
    msg.header.stamp = cv.ns_to_stamp(1_500_000_123)
    msg.angular_velocity.x, msg.linear_acceleration.z = 0.1, 9.81
    s = cv.imu_from_msg(msg)
    assert s.t_ns == 1_500_000_123 and s.w[0] == 0.1 and s.a[2] == 9.81
    msg.linear_acceleration.y = float("nan")
    with pytest.raises(cv.MessageError, match="imu: linear_acceleration: NaN"):
        cv.imu_from_msg(msg)


def image(encoding: str, pixels: np.ndarray, step_pad: int = 0,
          big_endian: bool = False) -> Image:
    h, w = pixels.shape[:2]
    raw = pixels.astype(pixels.dtype.newbyteorder(">" if big_endian else "<")).tobytes()
    row = len(raw) // h
    data = b"".join(raw[i * row:(i + 1) * row] + b"\0" * step_pad for i in range(h))
    msg = Image(height=h, width=w, encoding=encoding, step=row + step_pad,
                is_bigendian=int(big_endian))
    msg.data = data
    return msg


def test_every_encoding_becomes_the_same_grey_image() -> None:
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (6, 9)).astype(np.uint8)
    rgb = np.repeat(grey[..., None], 3, axis=2)
    cases = {
        "mono8": image("mono8", grey, step_pad=3),
        "mono16": image("mono16", grey.astype(np.uint16) << 8),
        "mono16be": image("mono16", grey.astype(np.uint16) << 8, big_endian=True),
        "rgb8": image("rgb8", rgb),
        "bgr8": image("bgr8", rgb),
        "rgba8": image("rgba8", np.concatenate([rgb, np.full((6, 9, 1), 255, np.uint8)], 2)),
        "bgra8": image("bgra8", np.concatenate([rgb, np.zeros((6, 9, 1), np.uint8)], 2)),
    }
    cases["MONO8"] = image("MONO8", grey)  # the encoding's case does not matter
    cases["Bgr8"] = image("Bgr8", rgb)
    for name, msg in cases.items():
        _, out = cv.image_from_msg(msg)
        assert out.dtype == np.uint8 and out.shape == (6, 9), name
        assert np.abs(out.astype(int) - grey).max() <= 1, name


def test_mono16_of_fewer_significant_bits() -> None:
    grey = np.random.default_rng(1).integers(0, 256, (5, 7)).astype(np.uint8)
    twelve = (grey.astype(np.uint16) << 4) | 0x0f  # a 12-bit camera's values, unshifted
    assert np.array_equal(cv.image_from_msg(image("mono16", twelve), mono16_bits=12)[1], grey)
    assert cv.image_from_msg(image("mono16", twelve))[1].max() <= 15  # the high byte: near black
    ten = grey.astype(np.uint16) << 2
    assert np.array_equal(cv.image_from_msg(image("mono16", ten, big_endian=True),
                                            mono16_bits=10)[1], grey)
    over = np.full((2, 2), 4096 + 100, np.uint16)  # beyond 12 bits: clipped, not wrapped
    assert np.all(cv.image_from_msg(image("mono16", over), mono16_bits=12)[1] == 255)
    for bits in (8, 17):
        with pytest.raises(ValueError, match="mono16_bits"):
            cv.image_from_msg(image("mono16", ten), mono16_bits=bits)


def test_colour_weights_follow_bt601() -> None:
    red = np.zeros((1, 1, 3), np.uint8)
    red[..., 0] = 200
    assert cv.image_from_msg(image("rgb8", red))[1][0, 0] == round(0.299 * 200)
    assert cv.image_from_msg(image("bgr8", red))[1][0, 0] == round(0.114 * 200)


@pytest.mark.parametrize(("change", "field"), [
    ({"encoding": "yuv422"}, "encoding"),
    ({"height": 0}, "height/width"),
    ({"step": 5}, "step"),
    ({"height": 7}, "data"),
])
def test_bad_images_name_the_field(change: dict[str, object], field: str) -> None:
    msg = image("mono8", np.zeros((6, 9), np.uint8))
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(cv.MessageError) as err:
        cv.image_from_msg(msg, "camera/image_raw")
    assert err.value.field == field and str(err.value).startswith("camera/image_raw: ")


def test_compressed_images_png_jpeg_and_16_bit_and_bad_bytes() -> None:
    import cv2

    grey = (np.random.default_rng(0).random((30, 40)) * 255).astype(np.uint8)
    msg = CompressedImage()
    msg.header.stamp = cv.ns_to_stamp(7)
    msg.format = "png"
    msg.data = cv2.imencode(".png", grey)[1].tobytes()
    t, out = cv.compressed_image_from_msg(msg)
    assert t == 7 and np.array_equal(out, grey)  # lossless, and rclpy's uint8[] as it comes
    msg.data = cv2.imencode(".png", (grey.astype(np.uint16) << 8) | 0x55)[1].tobytes()
    assert np.array_equal(cv.compressed_image_from_msg(msg)[1], grey)  # 16 bit: the high byte
    colour = np.repeat(grey[:, :, None], 3, axis=2)
    msg.format = "jpeg"
    msg.data = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_QUALITY, 100])[1].tobytes()
    out = cv.compressed_image_from_msg(msg)[1]
    assert out.shape == grey.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - grey).mean() < 3.0
    for bad in (b"", b"\x89PNG\r\n\x1a\n", b"no image at all"):
        msg.data = bad
        with pytest.raises(cv.MessageError) as err:
            cv.compressed_image_from_msg(msg, "camera/image_raw/compressed")
        assert err.value.field == "data"
        assert str(err.value).startswith("camera/image_raw/compressed: data: ")


def test_vo_pose_conversion() -> None:
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = cv.ns_to_stamp(42)
    msg.pose.pose.position.x = 1.5
    msg.pose.pose.orientation.w = 1.0
    z = cv.pose_from_msg(msg)
    assert z.t_ns == 42 and z.p_VC[0] == 1.5 and z.R is None
    cov = np.diag([0.01] * 3 + [0.001] * 3)
    msg.pose.covariance = cov.reshape(-1).tolist()
    R = cv.pose_from_msg(msg).R
    assert R is not None
    np.testing.assert_allclose(R, cov)
    msg.pose.pose.orientation.w = 1.005  # rounding: normalised
    np.testing.assert_allclose(cv.pose_from_msg(msg).q_VC, [1.0, 0.0, 0.0, 0.0])
    for w in (2.0, 1.05, 0.95):
        msg.pose.pose.orientation.w = w
        with pytest.raises(cv.MessageError, match="orientation: quaternion norm"):
            cv.pose_from_msg(msg)
    msg.pose.pose.orientation.w = 1.0
    for bad, problem in ((np.diag([0.01, -0.01, 0.01, 1e-3, 1e-3, 1e-3]), "not positive definite"),
                         (np.diag([0.01] * 5 + [np.nan]), "NaN or Inf")):
        msg.pose.covariance = bad.reshape(-1).tolist()
        with pytest.raises(cv.MessageError, match=f"vo_pose: pose.covariance: {problem}"):
            cv.pose_from_msg(msg)


def test_odometry_covariances_follow_rep103() -> None:
    rng = np.random.default_rng(1)
    A = rng.normal(size=(9, 9))
    P = A @ A.T
    q = quat_exp(np.array([0.1, -0.2, 1.0]))
    v_W = np.array([3.0, 1.0, 0.0])
    msg = cv.odometry_msg(10**9, np.array([1.0, 2.0, 3.0]), q, v_W, np.zeros(3), P, 1e-4)
    assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
    assert cv.quaternion_is_valid(msg)
    pc = np.array(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(pc[0:3, 0:3], P[0:3, 0:3])
    np.testing.assert_allclose(pc[3:6, 3:6], P[6:9, 6:9])
    np.testing.assert_allclose(pc[0:3, 3:6], P[0:3, 6:9])
    assert np.all(np.linalg.eigvalsh(pc) > 0)
    tw = msg.twist.twist.linear
    np.testing.assert_allclose([tw.x, tw.y, tw.z], quat_to_rot(q).T @ v_W)
    tc = np.array(msg.twist.covariance).reshape(6, 6)
    assert np.all(np.linalg.eigvalsh(tc) > 0)
    R = quat_to_rot(q)
    np.testing.assert_allclose(tc[0:3, 0:3], R.T @ P[3:6, 3:6] @ R, atol=1e-12)  # body frame
    np.testing.assert_allclose(tc[3:6, 3:6], 1e-4 * np.eye(3))
    for w in (1.001, float("nan")):
        msg.pose.pose.orientation.w = w
        assert not cv.quaternion_is_valid(msg)


def test_vo_pose_message_round_trip() -> None:
    from vio_ros.core.measurement import PoseMeasurement
    R = np.diag([1e-4, 2e-4, 3e-4, 1e-5, 2e-5, 3e-5])
    z = PoseMeasurement(1_700_000_000_123_456_789, np.array([1.0, -2.0, 0.5]),
                        np.array([0.9238795, 0.0, 0.3826834, 0.0]), R, map_id=3)
    msg = cv.vo_pose_msg(z, "vo_map_3")
    assert msg.header.frame_id == "vo_map_3"
    back = cv.pose_from_msg(msg, "vo_pose", map_id=3)
    assert back.t_ns == z.t_ns and back.map_id == 3
    np.testing.assert_allclose(back.p_VC, z.p_VC)
    np.testing.assert_allclose(back.q_VC, z.q_VC, atol=1e-7)
    assert back.R is not None
    np.testing.assert_allclose(back.R, R)
