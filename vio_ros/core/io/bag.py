"""
rosbag2 input for the offline runner (the ``rosbags`` library: no ROS needed).

A bag from ``malaga_to_bag`` (or any bag with sensor_msgs/Imu and sensor_msgs/Image or
CompressedImage) becomes the same dataset object as a EuRoC folder: IMU samples, frame stamps and
a frame iterator, the camera (intrinsics from the first camera_info, else the given config) and
an optional ground truth from a nav_msgs/Odometry topic.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio_ros.core.distortion import check_distortion, distortion_model
from vio_ros.core.eskf import ImuSample
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.euroc import EurocDataset, check_image_size
from vio_ros.core.io.formats import CameraConfig, ImuData
from vio_ros.core.io.images import ImageError, decode_compressed_grey, decode_grey
from vio_ros.core.options import ImuNoise
from vio_ros.core.trajectory import Trajectory

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


def _decode(ts: Any, raw: Any, msgtype: str) -> Any:
    """Deserialize one CDR message; None when its bytes do not decode (a damaged bag)."""
    try:
        return ts.deserialize_cdr(raw, msgtype)
    except Exception:  # rosbags raises assorted types on garbage bytes
        return None


def unread_counts(conns: list[Any], read: dict[str, int]) -> dict[str, int]:
    """
    Per topic, how many messages metadata.yaml lists on ``conns`` beyond ``read`` (topic -> n).

    Only the topics that fell short; a topic may have several connections.
    """
    listed = dict.fromkeys(read, 0)
    for c in conns:
        listed[c.topic] = listed.get(c.topic, 0) + int(c.msgcount)
    return {k: n - read.get(k, 0) for k, n in listed.items() if n > read.get(k, 0)}


@contextlib.contextmanager
def open_bag(root: Path) -> Iterator[Any]:
    """
    Open a rosbag2 directory with ``rosbags``' Reader; yield the open reader, close it after.

    A bag it cannot open (no or broken metadata.yaml, a missing or corrupt storage file) is a
    :class:`DataError` naming the directory: rosbags raises its own exception types, from the
    constructor or from ``open``.
    """
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(root)
        reader.open()
    except Exception as exc:  # rosbags raises its own types for broken bags
        raise DataError(root, f"cannot open the bag: {exc}") from None
    try:
        yield reader
    finally:
        reader.close()


@dataclass
class BagTopics:
    """Which topics hold what (defaults: the names malaga_to_bag writes)."""

    imu: str = "/imu/data"
    image: str = "/camera/image_raw"
    camera_info: str = "/camera/camera_info"
    ground_truth: str = "/ground_truth/odometry"


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


@dataclass
class BagDataset(EurocDataset):
    """
    A EurocDataset whose frames are read from a bag (sequentially).

    ``unreadable``: per topic read, how many of the messages its metadata.yaml lists could not
    be read or decoded (a damaged file: rosbags skips what it cannot parse); empty when whole.
    ``imu_dropped``: IMU messages left out as unusable (a value not finite or beyond an IMU's
    range, :meth:`ImuSample.problem`; or a stamp that does not increase).
    """

    topics: BagTopics = field(default_factory=BagTopics)
    unreadable: dict[str, int] = field(default_factory=dict)
    imu_dropped: int = 0

    def image(self, k: int) -> NDArray[np.uint8]:
        """Read frame k (a scan through the bag: use :meth:`images` to go through them all)."""
        for i, img in enumerate(self.images()):
            if i == k:
                return img
        raise DataError(self.root, f"no frame {k}")

    def stamped_images(self, skipped: list[Path], prefetch: int = 0,
                       ) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """
        Yield (stamp [ns], frame) in order, read sequentially from the bag.

        ``skipped`` stays as it is: the messages that do not decode were left out of
        ``frame_ns`` when the bag was indexed (``unreadable``).
        """
        yield from zip(self.frame_ns, self.images(prefetch))

    def images(self, prefetch: int = 0) -> Iterator[NDArray[np.uint8]]:
        """Yield the frames in stamp order as grey (H, W) uint8 arrays."""
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS2_JAZZY)
        wanted = set(self.frame_ns)
        with open_bag(self.root) as reader:
            conns = [c for c in reader.connections if c.topic == self.topics.image]
            for conn, _, raw in reader.messages(connections=conns):
                msg = _decode(ts, raw, conn.msgtype)
                if msg is None:
                    continue  # counted in ``unreadable`` when the dataset was read
                t = _stamp(msg)
                if t not in wanted:
                    continue
                yield _grey(msg, conn.msgtype, self.root, self.topics.image, t, self.camera)

    def window(self, start_s: float, duration_s: float | None) -> BagDataset:
        """Cut to the frames and IMU from ``start_s`` after the first frame, for ``duration_s``."""
        cut = EurocDataset.window(self, start_s, duration_s)
        return BagDataset(self.root, cut.frame_ns, cut.frame_files, self.camera, cut.imu,
                          self.noise, self.gt, topics=self.topics, unreadable=self.unreadable,
                          imu_dropped=self.imu_dropped)


def _grey(msg: Any, msgtype: str, root: Path, topic: str, t: int,
          camera: CameraConfig) -> NDArray[np.uint8]:
    """Decode an image message to grey (H, W) uint8; DataError names the topic and stamp."""
    where = f"{root}: {topic} at {t} ns"
    try:
        if msgtype.endswith("CompressedImage"):
            grey = decode_compressed_grey(msg.data)
        else:
            grey = decode_grey(msg.encoding, msg.height, msg.width, msg.step, msg.data,
                               bool(msg.is_bigendian))
    except ImageError as exc:
        raise DataError(where, str(exc)) from None
    return check_image_size(grey, camera, where)


def read_bag_dataset(path: str | Path, camera: CameraConfig, noise: ImuNoise,
                     topics: BagTopics | None = None) -> BagDataset:
    """
    Index a rosbag2 directory: IMU (all of it), frame stamps, camera_info, ground truth.

    ``camera`` gives ``T_BS`` (and the intrinsics when the bag has no camera_info).
    """
    from rosbags.typesys import Stores, get_typestore

    root = Path(path)
    if not (root / "metadata.yaml").is_file():
        raise DataError(root, "not a rosbag2 directory (no metadata.yaml)")
    tp = topics or BagTopics()
    ts = get_typestore(Stores.ROS2_JAZZY)
    imu_t: list[int] = []
    imu_w: list[list[float]] = []
    imu_a: list[list[float]] = []
    imu_dropped = 0
    frames: list[int] = []
    gt_t: list[int] = []
    gt_p: list[list[float]] = []
    gt_q: list[list[float]] = []
    info: Any = None
    with open_bag(root) as reader:
        by_topic = {c.topic: c for c in reader.connections}
        for name, want in ((tp.imu, ("sensor_msgs/msg/Imu",)), (tp.image, IMAGE_TYPES)):
            if name not in by_topic:
                raise DataError(root, f"topic {name} not in the bag (has: "
                                      f"{', '.join(sorted(by_topic))})")
            if by_topic[name].msgtype not in want:
                raise DataError(root, f"topic {name} is {by_topic[name].msgtype}, expected "
                                      f"{' or '.join(want)}")
        conns = [c for c in reader.connections
                 if c.topic in (tp.imu, tp.camera_info, tp.ground_truth)]
        img_conns = [by_topic[tp.image]]
        read = {c.topic: 0 for c in conns + img_conns}
        for conn, _, raw in reader.messages(connections=conns):
            msg: Any = _decode(ts, raw, conn.msgtype)
            if msg is None:
                continue
            read[conn.topic] += 1
            t = _stamp(msg)
            if conn.topic == tp.imu:
                w, a = msg.angular_velocity, msg.linear_acceleration
                vals = [w.x, w.y, w.z, a.x, a.y, a.z]
                if (ImuSample(t, np.array(vals[:3]), np.array(vals[3:])).problem() is not None
                        or (imu_t and t <= imu_t[-1])):
                    imu_dropped += 1  # non-finite, beyond an IMU's range, or not increasing
                    continue
                imu_t.append(t)
                imu_w.append(vals[:3])
                imu_a.append(vals[3:])
            elif conn.topic == tp.camera_info and info is None:
                info = msg
            elif conn.topic == tp.ground_truth and conn.msgtype == "nav_msgs/msg/Odometry":
                p, o = msg.pose.pose.position, msg.pose.pose.orientation
                if gt_t and t <= gt_t[-1]:
                    continue
                gt_t.append(t)
                gt_p.append([p.x, p.y, p.z])
                gt_q.append([o.w, o.x, o.y, o.z])
        # frame stamps from the headers (a header-only pass would need the whole message)
        for conn, _, raw in reader.messages(connections=img_conns):
            msg = _decode(ts, raw, conn.msgtype)
            if msg is None:
                continue
            read[conn.topic] += 1
            t = _stamp(msg)
            if not frames or t > frames[-1]:
                frames.append(t)
        unreadable = unread_counts(conns + img_conns, read)
    if len(imu_t) < 10 or len(frames) < 2:
        raise DataError(root, f"too little data: {len(imu_t)} IMU samples on {tp.imu}, "
                              f"{len(frames)} frames on {tp.image}")
    cam = CameraConfig(T_BS=camera.T_BS.copy(), intrinsics=camera.intrinsics.copy(),
                       distortion=camera.distortion.copy(), resolution=camera.resolution,
                       rate_hz=camera.rate_hz, distortion_model=camera.distortion_model)
    if info is not None:
        K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
        cam.intrinsics = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        cam.distortion = np.asarray(info.d, dtype=np.float64)  # every coefficient
        cam.distortion_model = distortion_model(info.distortion_model,
                                                f"{root}: {tp.camera_info}: distortion_model")
        check_distortion(cam.distortion_model, cam.distortion, f"{root}: {tp.camera_info}: d")
        cam.resolution = (int(info.width), int(info.height))
    if cam.resolution[0] <= 0 or not np.all(cam.intrinsics > 0):
        raise DataError(root, f"no {tp.camera_info} in the bag: give the intrinsics "
                              "(--camera-config or the parameter file's camera.*)")
    gt = None
    if len(gt_t) >= 2:
        q = np.array(gt_q)
        q[np.linalg.norm(q, axis=1) < 0.5] = [1.0, 0.0, 0.0, 0.0]
        gt = Trajectory(np.array(gt_t, dtype=np.int64), np.array(gt_p),
                        q / np.linalg.norm(q, axis=1, keepdims=True))
    imu = ImuData(np.array(imu_t, dtype=np.int64), np.array(imu_w), np.array(imu_a))
    return BagDataset(root, frames, [root] * len(frames), cam, imu, noise, gt, topics=tp,
                      unreadable=unreadable, imu_dropped=imu_dropped)
