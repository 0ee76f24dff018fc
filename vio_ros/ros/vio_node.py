"""
The ROS 2 node: IMU + camera in, metric odometry and a scale diagnostic out.

With ``vo_source: internal`` (default) the node runs the monocular VO (:class:`VisualOdometry`)
in a child process of its own (:class:`VoProcess`, parameter ``vo_process``; on a thread of the
node with ``vo_process: false``), fed by a thread (:class:`VoWorker`: a bounded queue that drops
the oldest frame and counts it), and fuses its camera poses with the IMU through the core
:class:`FusionPipeline`, each at its image stamp (a delayed update). With
``vo_source: external`` an outside VO's poses come on ``vo_pose`` instead. The callbacks only
convert messages and hand them on; bad messages are counted, never fatal. Topics (all remappable):

- in: ``imu`` (sensor_msgs/Imu), ``image`` (sensor_msgs/Image, mono8/mono16/rgb8/bgr8/rgba8/
  bgra8; or, with ``image_transport: compressed``, ``image/compressed``: sensor_msgs/
  CompressedImage, JPEG or PNG), optional ``camera_info`` (sensor_msgs/CameraInfo, else the
  ``camera.*`` parameters),
  ``vo_pose`` (geometry_msgs/PoseWithCovarianceStamped, external VO only)
- out: ``odometry`` (nav_msgs/Odometry), ``/diagnostics`` (diagnostic_msgs/DiagnosticArray),
  ``~/scale`` (geometry_msgs/Vector3Stamped: x = lambda, y = sigma_lambda [VO units / m],
  z = 1 when converged), ``~/vo_pose`` (geometry_msgs/PoseWithCovarianceStamped: the internal
  VO's camera pose in its own frame and unit, frame_id ``vo_map_<id>``), optional ``~/path``
  (nav_msgs/Path), ``/tf`` (``frame_id -> child_frame_id`` with every odometry message, parameter
  ``publish_tf``; see :mod:`vio_ros.ros.tf`)
"""

from __future__ import annotations

import contextlib
import dataclasses
import faulthandler
import sys
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (
    PoseStamped,
    PoseWithCovarianceStamped,
    TransformStamped,
    Vector3Stamped,
)
from nav_msgs.msg import Odometry, Path
from numpy.typing import NDArray
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu

from vio_ros.core.distortion import distortion_model
from vio_ros.core.geometry import quat_normalize, rot_to_quat, so3_log
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import MAX_TIME_OFFSET_S, transform_problem
from vio_ros.core.latency import LatencyHistogram
from vio_ros.core.options import ImuNoise, OptionsError, apply_overrides
from vio_ros.core.pipeline import FusionPipeline, Phase
from vio_ros.core.sim.renderer import MALAGA_K
from vio_ros.core.threads import limit_blas_threads
from vio_ros.core.vio import GyroIntegrator, frame_rotations
from vio_ros.core.vo.camera import CameraModel
from vio_ros.core.vo.odometry import VisualOdometry, VoState
from vio_ros.core.vo.process import VoProcess, VoProcessError
from vio_ros.core.vo.worker import VoProcessWorker, VoWorker, WorkerOutput
from vio_ros.ros.conversions import (
    MessageError,
    compressed_image_from_msg,
    image_from_msg,
    imu_from_msg,
    ns_to_stamp,
    odometry_msg,
    pose_from_msg,
    vo_pose_msg,
)
from vio_ros.ros.parameters import (
    declare_options,
    init_ros,
    option_descriptions,
    read_options,
)
from vio_ros.ros.tf import make_tf_sender, transform_from_odometry

# best effort subscribers accept both reliable and best-effort publishers
IMU_QOS = QoSProfile(depth=400, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.BEST_EFFORT)
VO_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.BEST_EFFORT)


@dataclasses.dataclass
class NodeCounters:
    """What the diagnostics report."""

    imu: int = 0
    vo: int = 0
    bad_imu: int = 0
    bad_vo: int = 0
    imu_gaps: int = 0
    odometry: int = 0
    tf: int = 0
    images: int = 0
    bad_images: int = 0
    camera_info: int = 0
    last_error: str = ""


class VioNode(Node):
    """IMU + external VO fusion node (see the module docstring for topics)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("vio_node", **kwargs)
        declare_options(self)
        desc = option_descriptions()
        for f in dataclasses.fields(ImuNoise):
            default = getattr(ImuNoise(), f.name)
            self.declare_parameter(f"imu.{f.name}", default, ParameterDescriptor(
                description=desc.get(f.name, ""), dynamic_typing=True))
        self.declare_parameter("vo_source", "internal", ParameterDescriptor(
            description="'internal': the in-process monocular VO on 'image'; 'external': VO "
                        "camera poses on 'vo_pose'"))
        self.declare_parameter("image_transport", "raw", ParameterDescriptor(
            description="'raw': sensor_msgs/Image on 'image'; 'compressed': sensor_msgs/"
                        "CompressedImage (JPEG, PNG) on 'image/compressed', as image_transport "
                        "names it"))
        self.declare_parameter("mono16_bits", 16, ParameterDescriptor(
            description="significant bits of mono16 images: 16, or 9-15 for a camera that "
                        "publishes its 10- or 12-bit values unshifted in mono16 [-]",
            additional_constraints="9 to 16"))
        self.declare_parameter("camera.T_BS", [float(v) for v in np.eye(4).reshape(-1)],
                               ParameterDescriptor(description="camera pose in the body, "
                                                               "4x4 row-major (16 numbers)"))
        self.declare_parameter("camera.intrinsics", [MALAGA_K[0, 0], MALAGA_K[1, 1],
                                                     MALAGA_K[0, 2], MALAGA_K[1, 2]],
                               ParameterDescriptor(description="fx, fy, cx, cy [px] (used "
                                                               "until a camera_info arrives)"))
        self.declare_parameter("camera.distortion", [0.0, 0.0, 0.0, 0.0], ParameterDescriptor(
            description="radial-tangential k1, k2, p1, p2[, k3[, k4, k5, k6]] or equidistant "
                        "k1..k4"))
        self.declare_parameter("camera.distortion_model", "radtan", ParameterDescriptor(
            description="radtan (radial-tangential, plumb_bob) or equidistant (fisheye)"))
        self.declare_parameter("camera.resolution", [800, 600], ParameterDescriptor(
            description="width, height [px]"))
        self.declare_parameter("use_camera_info", True, ParameterDescriptor(
            description="take the intrinsics from the first camera_info before the first image"))
        self.declare_parameter("vo_init_warn_s", 5.0, ParameterDescriptor(
            description="warn once when the filter has not started this long after the motion "
                        "started, with what the VO sees [s]"))
        self.declare_parameter("time_offset_s", 0.0, ParameterDescriptor(
            description="camera-IMU time offset, t_imu = t_cam + time_offset_s (vio_calibrate) "
                        "[s]; image stamps are moved onto the IMU clock"))
        self.declare_parameter("use_gyro_prior", True, ParameterDescriptor(
            description="give the VO the integrated gyro rotation between frames"))
        self.declare_parameter("vo_process", True, ParameterDescriptor(
            description="run the internal VO in a child process (its own interpreter lock, the "
                        "second core); false: on a thread of the node's process"))
        self.declare_parameter("image_queue_size", 2, ParameterDescriptor(
            description="frames waiting for the VO thread; the oldest is dropped beyond [-]"))
        self.declare_parameter("frame_id", "odom")
        self.declare_parameter("child_frame_id", "base_link")
        self.declare_parameter("publish_tf", True, ParameterDescriptor(
            description="broadcast frame_id -> child_frame_id on /tf with every odometry message"))
        self.declare_parameter("publish_path", False)
        self.declare_parameter("odometry_rate_hz", 0.0, ParameterDescriptor(
            description="odometry publication rate [Hz]; 0 = every IMU sample",
            additional_constraints=">= 0"))
        self.declare_parameter("diagnostics_period_s", 1.0)
        self._warn_unknown_overrides()
        options = read_options(self)
        noise = self._read_noise()
        self.vo_source = str(self.get_parameter("vo_source").value)
        if self.vo_source not in ("internal", "external"):
            raise OptionsError(f"parameter vo_source = {self.vo_source!r}: 'internal' or "
                               "'external'")
        self.image_transport = str(self.get_parameter("image_transport").value)
        if self.image_transport not in ("raw", "compressed"):
            raise OptionsError(f"parameter image_transport = {self.image_transport!r}: 'raw' "
                               "or 'compressed'")
        self.mono16_bits = self.get_parameter("mono16_bits").value
        if not (isinstance(self.mono16_bits, int) and 9 <= self.mono16_bits <= 16):
            raise OptionsError(f"parameter mono16_bits = {self.mono16_bits!r}: an integer from "
                               "9 to 16")
        self._dark_mono16_warned = False
        # the first mono16 frame decides whether to warn; none is checked after it
        self._mono16_undecided = self.mono16_bits == 16
        self.options = options
        self.camera = self._read_camera()
        offset = float(self.get_parameter("time_offset_s").value)
        if not (np.isfinite(offset) and abs(offset) <= MAX_TIME_OFFSET_S):
            raise OptionsError(f"parameter time_offset_s = {offset}: a finite offset within "
                               f"+-{MAX_TIME_OFFSET_S:g} s")
        self._offset_ns = round(offset * 1e9)
        self._vo_init_warn_s = float(self.get_parameter("vo_init_warn_s").value)
        if not self._vo_init_warn_s > 0.0:
            raise OptionsError(f"parameter vo_init_warn_s = {self._vo_init_warn_s}: must be > 0")
        self._vo_warned = False
        self.queue_size = int(self.get_parameter("image_queue_size").value)
        if self.queue_size < 1:
            raise OptionsError(f"parameter image_queue_size = {self.queue_size}: must be >= 1")
        T = np.asarray(self.get_parameter("camera.T_BS").value, dtype=np.float64)
        if T.shape != (16,) or not np.all(np.isfinite(T)):
            raise OptionsError("parameter camera.T_BS: needs 16 finite numbers (4x4 row-major)")
        T = T.reshape(4, 4)
        problem = transform_problem(T)
        if problem is not None:
            raise OptionsError(f"parameter camera.T_BS: {problem}")
        R = T[:3, :3]
        odom_rate = float(self.get_parameter("odometry_rate_hz").value)
        if not odom_rate >= 0.0:
            raise OptionsError(f"parameter odometry_rate_hz = {odom_rate}: must be >= 0")
        self._odom_period_ns = int(1e9 / odom_rate) if odom_rate > 0 else 0
        self._last_odom_ns: int | None = None
        period = float(self.get_parameter("diagnostics_period_s").value)
        if not period > 0.0:
            raise OptionsError(f"parameter diagnostics_period_s = {period}: must be > 0")
        self.noise = noise
        # the node runs for hours: keep the last records only (the scale re-check looks back
        # at most init.scale_check_s or auto_check_s, 20 s = 400 VO poses at 20 Hz)
        self.pipeline = FusionPipeline(options, noise, q_IC=rot_to_quat(R), p_IC=T[:3, 3],
                                       keep_records=2000)
        self.frame_id = str(self.get_parameter("frame_id").value)
        self.child_frame_id = str(self.get_parameter("child_frame_id").value)
        self.counters = NodeCounters()
        self._last_imu_ns: int | None = None
        self._imu_period_ns = int(1e9 / noise.rate_hz)
        self._imu_rate_window: list[int] = []
        self._n_updates = 0
        self._faulty_vo_runs = 0  # the pipeline's faulty_vo_runs already warned about
        self.pub_odom = self.create_publisher(Odometry, "odometry", 50)
        self.pub_scale = self.create_publisher(Vector3Stamped, "~/scale", 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.pub_vo = self.create_publisher(PoseWithCovarianceStamped, "~/vo_pose", 20)
        self.pub_path = (self.create_publisher(Path, "~/path", 1)
                         if self.get_parameter("publish_path").value else None)
        self._path = Path()
        self._send_tf: Callable[[TransformStamped], None] | None = None
        self.tf_backend = "off"
        if self.get_parameter("publish_tf").value:
            self._send_tf, backend = make_tf_sender(self)
            self.tf_backend = backend if self._send_tf is not None else "unavailable"
            if self._send_tf is None:
                self.get_logger().warning(f"publish_tf: no /tf broadcast: {backend}")
        self.gyro = GyroIntegrator()
        self._R_IC = R.copy()
        self.use_gyro_prior = bool(self.get_parameter("use_gyro_prior").value)
        self.worker: VoWorker | None = None
        # started now, and waited for (1-2 s to import OpenCV), so that the first images do not
        # wait in the bounded queue for a VO that is not there yet
        self._vo_process: VoProcess | None = None
        if self.vo_source == "internal" and self.get_parameter("vo_process").value:
            self._vo_process = VoProcess()
            try:
                self._vo_process.sync()
            except VoProcessError as exc:  # e.g. the child cannot import the VO here
                self._vo_process.close()
                self._vo_process = None
                self.get_logger().error(f"vo_process: the VO process did not start ({exc}); "
                                        "the VO runs on a thread of the node instead")
        self.vo_state = "waiting for images" if self.vo_source == "internal" else "external"
        self._last_image_ns: int | None = None
        # image arrival -> the first odometry message that includes its VO update, for every
        # update (on arrival or delayed until the IMU reaches its stamp), over the whole run
        self.latency = LatencyHistogram()
        self._awaiting: deque[tuple[int, float]] = deque(maxlen=1000)  # (stamp, arrival)
        # (image stamp [ns], time.monotonic() when odometry with its update went out)
        self.fused_images: deque[tuple[int, float]] = deque(maxlen=2000)
        self._vo_ms: list[float] = []
        self._wake = self.create_guard_condition(self._on_vo_results)
        self.create_subscription(Imu, "imu", self._on_imu, IMU_QOS)
        if self.vo_source == "external":
            self.create_subscription(PoseWithCovarianceStamped, "vo_pose", self._on_vo, VO_QOS)
        else:
            if self.image_transport == "compressed":
                self.create_subscription(CompressedImage, "image/compressed",
                                         self._on_compressed_image, qos_profile_sensor_data)
            else:
                self.create_subscription(Image, "image", self._on_image, qos_profile_sensor_data)
            self.create_subscription(CameraInfo, "camera_info", self._on_camera_info,
                                     qos_profile_sensor_data)
        self.create_timer(period, self.publish_diagnostics)

    def _warn_unknown_overrides(self) -> None:
        """
        Warn once of parameter overrides (``-p``, a params file) no parameter is declared for.

        rclpy ignores them silently, so a misspelt name (``filter.vo_sigmap``) would run with
        the default; not an error, as a params file may hold other nodes' parameters (``/**``).
        """
        overrides = getattr(self, "_parameter_overrides", {})  # rclpy keeps them privately
        unknown = sorted(n for n in overrides if not self.has_parameter(n))
        if unknown:
            self.get_logger().warning(
                f"parameters set but not known to vio_node, ignored: {', '.join(unknown)} "
                "(`ros2 param list` shows the known ones)")

    def _read_camera(self) -> CameraModel:
        intr = [float(v) for v in self.get_parameter("camera.intrinsics").value]
        dist = [float(v) for v in self.get_parameter("camera.distortion").value]
        res = [int(v) for v in self.get_parameter("camera.resolution").value]
        if len(intr) != 4 or not all(np.isfinite(intr)) or min(intr[0], intr[1]) <= 0:
            raise OptionsError(f"parameter camera.intrinsics = {intr}: fx, fy > 0, cx, cy")
        if not all(np.isfinite(dist)):
            raise OptionsError(f"parameter camera.distortion = {dist}: must be finite")
        if len(res) != 2 or min(res) <= 0:
            raise OptionsError(f"parameter camera.resolution = {res}: width, height > 0")
        K = np.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])
        model = str(self.get_parameter("camera.distortion_model").value)
        try:
            return CameraModel(K, res[0], res[1], np.array(dist), model)
        except DataError as exc:
            raise OptionsError(f"parameters camera.distortion_model = {model!r}, "
                               f"camera.distortion = {dist}: {exc}") from None

    def _read_noise(self) -> ImuNoise:
        noise = ImuNoise()
        values = {f.name: self.get_parameter(f"imu.{f.name}").value
                  for f in dataclasses.fields(ImuNoise)}
        try:
            apply_overrides(noise, values, "parameter imu")
            noise.validate()
        except OptionsError as exc:
            raise OptionsError(str(exc).replace("imu.", "parameter imu.", 1)
                               if "parameter" not in str(exc) else str(exc)) from None
        return noise

    # ------------------------------------------------------------------ callbacks
    def _on_imu(self, msg: Imu) -> None:
        try:
            sample = imu_from_msg(msg, "imu")
        except MessageError as exc:
            self._bad("imu", str(exc))
            return
        if self._last_imu_ns is not None and \
                sample.t_ns - self._last_imu_ns > 5 * self._imu_period_ns:
            self.counters.imu_gaps += 1
        if not self.pipeline.add_imu(sample):
            self._bad("imu", f"imu: {self.pipeline.last_imu_problem}")
            return
        self._last_imu_ns = sample.t_ns
        self.gyro.add(sample.t_ns, sample.w)
        self.counters.imu += 1
        self._imu_rate_window.append(sample.t_ns)
        if len(self._imu_rate_window) > 400:
            del self._imu_rate_window[:200]
        due = (self._last_odom_ns is None or self._odom_period_ns == 0
               or sample.t_ns - self._last_odom_ns >= self._odom_period_ns)
        pipe = self.pipeline
        if due and (pipe.phase is Phase.RUNNING or pipe.holding or pipe.dead_reckoning):
            self._publish_odometry(sample.t_ns, sample.w)
            self._last_odom_ns = sample.t_ns
            self._settle_latency()
        self._warn_if_vo_does_not_start(sample.t_ns)
        self._scale_if_updated()

    def _warn_if_vo_does_not_start(self, t_ns: int) -> None:
        """Log once at WARN when the VO has not started ``vo_init_warn_s`` after the motion."""
        m = self.pipeline.motion_ns
        if self._vo_warned or m is None or self.pipeline.phase is Phase.RUNNING \
                or (t_ns - m) * 1e-9 < self._vo_init_warn_s:
            return
        self._vo_warned = True
        seen = "no images yet"
        if self.worker is not None:
            a = self.worker.init_attempt  # replaced whole per attempt: a consistent read
            h = "" if a.homography_estimated else "at most "
            seen = (f"VO {self.vo_state}: {a.tracks} tracks, median flow {a.flow_px:.1f} px, "
                    f"{a.essential_inliers} essential-matrix inliers, homography ratio "
                    f"{h}{a.homography_ratio:.2f}, {a.points} points at median "
                    f"{a.median_angle_deg:.2f} deg ({a.reason})")
        self.get_logger().warning(
            f"moving for {self._vo_init_warn_s:g} s and the filter has not started "
            f"({self.pipeline.phase.value}); odometry is IMU dead reckoning, its covariance "
            f"growing. {seen}")

    def _on_camera_info(self, msg: CameraInfo) -> None:
        if self.worker is not None or not self.get_parameter("use_camera_info").value:
            return
        K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        d = np.asarray(msg.d, dtype=np.float64)
        try:
            if not np.all(np.isfinite(d)):
                raise DataError("camera_info: d", "NaN or Inf coefficient")
            # every coefficient is kept (rational_polynomial: k4..k6 too; equidistant: k1..k4)
            self.camera = CameraModel(K, int(msg.width), int(msg.height), d,
                                      distortion_model(msg.distortion_model,
                                                       "camera_info: distortion_model"))
        except DataError as exc:
            self._bad("image", f"camera_info: {exc}")
            return
        self.counters.camera_info += 1

    def _on_image(self, msg: Image) -> None:
        self._take_image(lambda: self._mono16_checked(msg))

    def _mono16_checked(self, msg: Image) -> tuple[int, NDArray[np.uint8]]:
        """
        Convert an Image; warn once when mono16 frames look like unshifted 12-bit ones.

        Judged on the first mono16 frame only: no pass over every frame after it.
        """
        t_ns, grey = image_from_msg(msg, "image", self.mono16_bits)
        if self._mono16_undecided and msg.encoding.lower() == "mono16" and grey.size:
            self._mono16_undecided = False
            if int(grey.max()) < 16:
                self._dark_mono16_warned = True
                self.get_logger().warn(
                    "image: mono16 values all below 4096 (grey 0-15 after the high byte): a "
                    "12-bit camera publishing unshifted values? Set the parameter mono16_bits "
                    "(12)")
        return t_ns, grey

    def _on_compressed_image(self, msg: CompressedImage) -> None:
        self._take_image(lambda: compressed_image_from_msg(msg, "image/compressed"))

    def _take_image(self, convert: Callable[[], tuple[int, NDArray[np.uint8]]]) -> None:
        """
        Decode a frame, check it and hand it to the VO; a bad one is counted.

        ``convert`` returns the frame's stamp [ns] on the camera clock and its grey image.
        """
        try:
            t_ns, grey = convert()
        except MessageError as exc:
            self._bad("image", str(exc))
            return
        t_ns += self._offset_ns  # onto the IMU clock
        cam = self.camera
        if grey.shape != (cam.height, cam.width):
            self._bad("image", f"image: height/width: {grey.shape[1]}x{grey.shape[0]} differs "
                               f"from the camera's {cam.width}x{cam.height}")
            return
        if self._last_image_ns is not None and t_ns <= self._last_image_ns:
            self._bad("image", f"image: header.stamp: {t_ns} ns does not increase")
            return
        if self.worker is None:
            if self._vo_process is None:
                self.worker = VoWorker(VisualOdometry(cam, self.options.vo), self.queue_size,
                                       self._wake.trigger)
            else:
                self.worker = VoProcessWorker(self._vo_process.configure(cam, self.options.vo),
                                              self.queue_size, self._wake.trigger)
        prior, gyro = None, None
        if self.use_gyro_prior and self._last_image_ns is not None:
            bias = self.pipeline.gyro_bias_estimate() if self.options.vo.ba_gyro_prior else None
            prior, gyro = frame_rotations(self.gyro, self._last_image_ns, t_ns, self._R_IC, bias,
                                          self.noise.gyro_noise_density)
        self._last_image_ns = t_ns
        self.counters.images += 1
        self.worker.submit(grey, t_ns, prior, gyro)

    def _on_vo_results(self) -> None:
        """Executor thread: fuse the VO results (each at its image stamp), then publish."""
        if self.worker is None:
            return
        for out in self.worker.poll():
            self._fuse_vo_result(out)

    def _fuse_vo_result(self, out: WorkerOutput) -> None:
        r = out.result
        self.vo_state = r.state.value
        self._vo_ms.append(out.vo_s * 1e3)
        meas = r.measurement()
        if meas is None:
            return
        self.pub_vo.publish(vo_pose_msg(meas, f"vo_map_{meas.map_id}"))
        self.counters.vo += 1
        n = self.pipeline.stats.updates + self.pipeline.stats.rejected_updates
        self.pipeline.add_vo(meas)
        if self.pipeline.phase is Phase.RUNNING:
            self._awaiting.append((meas.t_ns, out.received_s))
        self._scale_if_updated()
        done = self.pipeline.stats.updates + self.pipeline.stats.rejected_updates
        if done > n and self.pipeline.phase is Phase.RUNNING and self._last_imu_ns is not None:
            x = self.pipeline.filter
            w = self.gyro_last()
            self._publish_odometry(x.t_ns or self._last_imu_ns, w)
            self._settle_latency()
        if len(self._vo_ms) > 400:
            del self._vo_ms[:200]

    def gyro_last(self) -> np.ndarray:
        """Return the newest gyro sample (rad/s, IMU frame) for the odometry twist."""
        last = self.gyro.last_rate()
        return last if last is not None else np.zeros(3)

    def latency_ms(self, q: float = 95.0) -> float:
        """Return the image arrival -> odometry-with-that-update latency percentile [ms]."""
        return self.latency.percentile(q)

    def _settle_latency(self) -> None:
        """After an odometry message: the images whose VO update it includes get their latency."""
        f = self.pipeline.filter
        last = f.last_pose_ns if self.pipeline.phase is Phase.RUNNING else None
        if last is None:
            self._awaiting.clear()  # restarted or not running: those poses were not filtered
            return
        now = time.monotonic()
        while self._awaiting and self._awaiting[0][0] <= last:
            t_ns, arrival = self._awaiting.popleft()
            self.latency.add((now - arrival) * 1e3)
            self.fused_images.append((t_ns, now))

    @property
    def vo_process(self) -> VoProcess | None:
        """Return the VO's child process, or None when the VO runs on a thread of the node."""
        return self._vo_process

    def destroy_node(self) -> None:
        """Stop and join the VO thread (and end the VO process), then destroy the node."""
        if self.worker is not None:
            self.worker.stop()
        if self._vo_process is not None:
            self._vo_process.close()
        super().destroy_node()

    def _on_vo(self, msg: PoseWithCovarianceStamped) -> None:
        try:
            pose = pose_from_msg(msg, "vo_pose")
        except MessageError as exc:
            self._bad("vo", str(exc))
            return
        self.counters.vo += 1
        self.pipeline.add_vo(pose)  # applied once the IMU has passed its stamp
        self._scale_if_updated()

    def _scale_if_updated(self) -> None:
        n = self.pipeline.stats.updates + self.pipeline.stats.rejected_updates
        if n != self._n_updates:
            self._n_updates = n
            self._publish_scale()
            self._warn_if_vo_faulty()

    def _warn_if_vo_faulty(self) -> None:
        """Log at WARN (and as last_error) each run of gated VO poses taken for a faulty VO."""
        runs = self.pipeline.stats.faulty_vo_runs
        if runs == self._faulty_vo_runs:
            return
        self._faulty_vo_runs = runs
        text = (f"vo: {self.options.filter.max_consecutive_rejections} poses in a row gated and "
                "not following the motion (frozen, zeros or junk, not a jump): the filter "
                f"coasts on the IMU and keeps its VO frame (faulty_vo_runs {runs})")
        self.counters.last_error = text
        self.get_logger().warning(text)

    def _bad(self, kind: str, text: str) -> None:
        if kind == "imu":
            self.counters.bad_imu += 1
        elif kind == "image":
            self.counters.bad_images += 1
        else:
            self.counters.bad_vo += 1
        self.counters.last_error = text
        self.get_logger().warning(text, throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ outputs
    def _publish_odometry(self, t_ns: int, w_meas: np.ndarray) -> None:
        f = self.pipeline.filter
        x = f.x
        w_var = self.noise.gyro_noise_density**2 * self.noise.rate_hz
        msg = odometry_msg(t_ns, x.p_WI, quat_normalize(x.q_WI), x.v_WI, w_meas - x.b_g,
                           f.P[0:9, 0:9], w_var, self.frame_id, self.child_frame_id)
        self.pub_odom.publish(msg)
        self.counters.odometry += 1
        if self._send_tf is not None:
            self._send_tf(transform_from_odometry(msg))
            self.counters.tf += 1
        if self.pub_path is not None and self.counters.odometry % 20 == 0:
            ps = PoseStamped()
            ps.header = msg.header
            ps.pose = msg.pose.pose
            self._path.header = msg.header
            self._path.poses.append(ps)
            self.pub_path.publish(self._path)

    def _converged(self) -> bool:
        f = self.pipeline.filter
        return self.pipeline.phase is Phase.RUNNING and f.scale_sigma() < 0.05 * f.scale

    def _publish_scale(self) -> None:
        if self.pipeline.phase is not Phase.RUNNING:
            return
        f = self.pipeline.filter
        msg = Vector3Stamped()
        msg.header.stamp = ns_to_stamp(f.t_ns or 0)
        msg.header.frame_id = self.frame_id
        msg.vector.x = f.scale
        msg.vector.y = f.scale_sigma()
        msg.vector.z = 1.0 if self._converged() else 0.0
        self.pub_scale.publish(msg)

    def diagnostic_status(self) -> DiagnosticStatus:
        """Build the "scale" status: OK converged, WARN initialising/unconverged, ERROR no IMU."""
        st = self.pipeline.stats
        c = self.counters
        f = self.pipeline.filter
        running = self.pipeline.phase is Phase.RUNNING
        rate = 0.0
        w = self._imu_rate_window
        if len(w) > 10 and w[-1] > w[0]:
            rate = (len(w) - 1) / ((w[-1] - w[0]) * 1e-9)
        status = DiagnosticStatus(name="vio_ros: scale", hardware_id="vio_node")
        if c.imu == 0:
            status.level, status.message = DiagnosticStatus.ERROR, "no IMU data"
        elif self.vo_source == "internal" and self.vo_state == VoState.LOST.value:
            status.level, status.message = DiagnosticStatus.WARN, "VO lost; re-initialising"
        elif not running:
            status.level = DiagnosticStatus.WARN
            if self.pipeline.holding:
                status.message = f"holding the standstill (VO {self.vo_state})"
            elif self.pipeline.dead_reckoning:
                status.message = (f"IMU dead reckoning, covariance growing: the filter has not "
                                  f"started ({self.pipeline.phase.value}, VO {self.vo_state})")
            else:
                status.message = (f"initialising ({self.pipeline.phase.value}, "
                                  f"VO {self.vo_state})")
        elif not self._converged():
            status.level, status.message = DiagnosticStatus.WARN, "scale not converged"
        else:
            status.level, status.message = DiagnosticStatus.OK, "scale converged"
        vo_stats = self.worker.stats if self.worker is not None else None
        mean = f.mean_scale() if running else None
        values = {
            "lambda": f"{f.scale:.6f}" if running else "nan",
            "sigma_lambda": f"{f.scale_sigma():.6f}" if running else "nan",
            # the unit-wander model's mean unit (filter.scale_wander_sigma > 0), else nan
            "mean_lambda": f"{mean[0]:.6f}" if mean else "nan",
            "sigma_mean_lambda": f"{mean[1]:.6f}" if mean else "nan",
            "converged": str(self._converged()).lower(),
            "filter_state": ("holding" if self.pipeline.holding else "dead_reckoning"
                             if self.pipeline.dead_reckoning else self.pipeline.phase.value),
            "vo_state": self.vo_state,
            "images": str(c.images),
            "bad_images": str(c.bad_images),
            "dropped_frames": str(self.worker.dropped if self.worker is not None else 0),
            "vo_errors": str(self.worker.errors if self.worker is not None else 0),
            "vo_last_error": self.worker.last_error if self.worker is not None else "",
            # the VO's own process (parameter vo_process) and how often it had to be restarted
            "vo_process": ("off" if self._vo_process is None else
                           f"{'running' if self._vo_process.alive() else 'ended'}, "
                           f"{self._vo_process.restarts} restarts, "
                           f"{self._vo_process.cpu_s:.1f} s CPU"),
            "vo_ms_median": f"{np.median(self._vo_ms):.2f}" if self._vo_ms else "nan",
            # the VO thread's counters (plain ints, read without a lock)
            "vo_keyframes": str(vo_stats.keyframes if vo_stats else 0),
            "vo_ground_fits": str(vo_stats.ground_fits if vo_stats else 0),  # vo.ground_scale
            # tracking failures, and how they ended: the map found again, or a new map (unit)
            "vo_lost": str(vo_stats.lost if vo_stats else 0),
            "vo_relocalizations": str(vo_stats.relocalizations if vo_stats else 0),
            "vo_reinitializations": str(vo_stats.reinitializations if vo_stats else 0),
            "image_to_odometry_latency_ms_p50": f"{self.latency_ms(50):.2f}",
            "image_to_odometry_latency_ms_p95": f"{self.latency_ms(95):.2f}",
            "image_to_odometry_latency_ms_p99": f"{self.latency_ms(99):.2f}",
            "image_to_odometry_latency_ms_max": f"{self.latency.max_ms:.2f}",
            "latency_samples": str(self.latency.count),  # every VO update, the whole run
            "updates": str(st.updates),
            "rejected_updates": str(st.rejected_updates),
            "reanchors": str(st.reanchors),
            "faulty_vo_runs": str(st.faulty_vo_runs),  # gated runs not re-anchored on
            "scale_restarts": str(st.reasons.get("scale_restart", 0)),  # lambda0 re-check
            # the accepted updates' NIS (6 dof) and its split (PipelineStats.innovation_summary):
            # each block's NIS (3 dof), per axis the residuals' RMS, the sqrt R assumed and the
            # filter's own sqrt H P H^T (VO-frame position [VO units], then rotation [rad])
            **_innovation_values({"nis_mean": st.nis_mean, **st.innovation_summary()}),
            "out_of_order_vo": str(st.reasons.get("out_of_order", 0)),
            # the camera calibration in use (vio_calibrate: offset, rotation, focal length)
            "time_offset_s": f"{self._offset_ns * 1e-9:.6f}",
            # the VO's remaining clock offset the filter estimates on top of it, and its std
            "time_offset_estimate_s": self._time_offset_estimate(),
            "camera_fx": f"{self.camera.K[0, 0]:.3f}",
            "camera_fy": f"{self.camera.K[1, 1]:.3f}",
            "camera_distortion_model": self.camera.model,
            "R_IC_rotvec_rad": " ".join(f"{v:.6f}" for v in so3_log(self._R_IC)),
            "tf": f"{self.tf_backend} ({c.tf} sent)",
            "imu_messages": str(c.imu),
            "bad_imu_messages": str(c.bad_imu),
            "bad_vo_messages": str(c.bad_vo),
            "imu_gaps": str(c.imu_gaps),
            "imu_rate_hz": f"{rate:.1f}",
            "last_error": c.last_error,
        }
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return status

    def _time_offset_estimate(self) -> str:
        """Return the filter's VO clock offset as "td +- std" [s], or "off"/"nan" before it runs."""
        td = self.pipeline.filter.time_offset
        if td is None:
            return "off"
        if self.pipeline.phase is not Phase.RUNNING:
            return "nan"
        return f"{td[0]:.6f} +- {td[1]:.6f}"

    def publish_diagnostics(self) -> None:
        """Publish /diagnostics (and ~/scale)."""
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [self.diagnostic_status()]
        self.pub_diag.publish(msg)
        self._publish_scale()


STOP_GRACE_S = 10.0  # longest a stop may take, VO thread and ROS teardown included [s]


def start(argv: list[str]) -> SingleThreadedExecutor | int:
    """
    Run ``rclpy.init`` with ``argv`` and build the node's executor; an exit code on bad arguments.

    The executor comes before the node so that a stop can end its spin at any moment after
    this. :mod:`vio_ros.ros.node_main` runs this with SIGINT and SIGTERM blocked: rclpy's
    ``Executor.__init__`` on a context that a stop has just shut down raises half-way, and the
    half-built executor's and guard condition's ``__del__`` printed "Exception ignored ...
    AttributeError" tracebacks (1 of 12 stops 2 s after the start and 1 of 200 random stops,
    under load).
    """
    failed = init_ros(argv, "vio_node")
    if failed is not None:
        return failed
    return SingleThreadedExecutor()


def main(argv: list[str] | None = None, stop_grace_s: float | None = STOP_GRACE_S) -> int:
    """Run the node: :func:`start` with ``argv`` (default ``sys.argv``), then :func:`run`."""
    started = start(argv if argv is not None else sys.argv)
    if isinstance(started, int):
        return started
    return run(started, stop_grace_s)


def run(executor: SingleThreadedExecutor, stop_grace_s: float | None = STOP_GRACE_S) -> int:
    """
    Build the node and spin it on ``executor`` until a stop; bad parameters exit 2.

    A stop (Ctrl-C, SIGTERM) is rclpy's signal handler shutting the context down, wherever
    the node is. A process entry point: once the spin has ended, a stop still unfinished after
    ``stop_grace_s`` ends the process (exit 1, every thread's traceback on stderr); None turns
    that off (in-process callers).
    """
    blas = limit_blas_threads()  # the VO thread and the filter share two cores
    node: VioNode | None = None
    code = 0
    try:
        node = VioNode()
        node.get_logger().info(f"BLAS: {blas}")
        rclpy.spin(node, executor)
    except (OptionsError, ParameterException) as exc:  # ours, and rclpy's type checks
        print(f"vio_node: error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # a SIGINT/SIGTERM shuts the context down wherever the node is, also while it is still
        # being built (create_publisher: "rcl node's context is invalid") or inside spin: that
        # is a stop, not an error. Anything else with the context alive is a real error.
        if rclpy.ok():
            raise
    finally:
        if stop_grace_s is not None:
            # a stop that cannot finish (the VO thread, DDS teardown, a lock a signal left
            # held) must not leave the process hanging: faulthandler's own thread (no GIL
            # needed) dumps every thread's traceback and exits 1, also from the interpreter's
            # teardown after this function has returned
            faulthandler.dump_traceback_later(stop_grace_s, exit=True)
        if node is not None:
            with contextlib.suppress(Exception):  # the context may be gone already
                node.destroy_node()
        with contextlib.suppress(Exception):
            executor.shutdown()
        try:
            rclpy.try_shutdown()
        except Exception:
            # a signal's own shutdown can land between try_shutdown's ok() check and its
            # shutdown ("rcl_shutdown already called"): a stop, as long as the context is down
            if rclpy.ok():
                raise
    return code


def _innovation_values(summary: dict[str, Any]) -> dict[str, str]:
    """Diagnostic strings of :meth:`PipelineStats.innovation_summary` ("nan" before updates)."""
    out = {}
    for key, value in summary.items():
        if value is None:
            out[key] = "nan"
        elif isinstance(value, list):
            out[key] = " ".join(f"{v:.6g}" for v in value)
        else:
            out[key] = f"{value:.3f}"
    return out


if __name__ == "__main__":
    raise SystemExit(main())
