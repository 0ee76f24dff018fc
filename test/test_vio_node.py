"""
Test vio_node in-process.

The node under test and a helper node with publishers share one process and one executor, with
deadlines instead of sleeps (the tf2_ros_py test pattern).
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu

from vio_ros.core.evaluation.alignment import ate_rms, umeyama
from vio_ros.core.evaluation.fusion import FusionInputs
from vio_ros.core.io.euroc import EurocDataset, read_euroc_dataset
from vio_ros.core.options import OptionsError
from vio_ros.core.pipeline import Phase
from vio_ros.core.vo.odometry import VisualOdometry, VoResult, VoState
from vio_ros.core.vo.tracks import GyroRotation
from vio_ros.ros.conversions import ns_to_stamp, stamp_to_ns
from vio_ros.ros.vio_node import VioNode

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ.get("ROS_DOMAIN_ID", "0")) or 42)
    yield ctx
    rclpy.try_shutdown(context=ctx)


class Rig:
    """Node under test + a helper node publishing IMU/VO and recording the outputs."""

    WAIT_S = 2.0  # default deadline of wait() [s]

    def __init__(self, ctx: Context, inputs: FusionInputs,
                 overrides: list[Parameter] | None = None) -> None:
        T = inputs.camera.T_BS
        params = [Parameter("camera.T_BS", value=[float(v) for v in T.reshape(-1)]),
                  Parameter("imu.rate_hz", value=200.0), Parameter("vo_source", value="external"),
                  *(overrides or [])]
        self.node = VioNode(context=ctx, parameter_overrides=params)
        self.helper = Node("vio_test_helper", context=ctx)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.helper)
        self.pub_imu = self.helper.create_publisher(Imu, "imu", 50)
        self.pub_vo = self.helper.create_publisher(PoseWithCovarianceStamped, "vo_pose", 10)
        self.odom: list[Odometry] = []
        self.scale: list[Vector3Stamped] = []
        self.diag: list[DiagnosticArray] = []
        self.helper.create_subscription(Odometry, "odometry", self.odom.append, 100)
        self.helper.create_subscription(Vector3Stamped, "vio_node/scale", self.scale.append, 10)
        self.helper.create_subscription(DiagnosticArray, "/diagnostics", self.diag.append, 10)
        deadline = time.monotonic() + 5.0
        while (self.pub_imu.get_subscription_count() == 0
               or self.pub_vo.get_subscription_count() == 0) and time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.01)

    def fresh_diagnostics(self) -> DiagnosticArray:
        """Publish the diagnostics now and return that message (not an earlier periodic one)."""
        n = len(self.diag)
        self.node.publish_diagnostics()
        assert self.wait(lambda: len(self.diag) > n)
        return self.diag[-1]

    def wait(self, cond, timeout: float | None = None) -> bool:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + (self.WAIT_S if timeout is None else timeout)
        while not cond() and time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.005)
        return bool(cond())

    def send_imu(self, t_ns: int, w: np.ndarray, a: np.ndarray) -> bool:
        msg = Imu()
        msg.header.stamp = ns_to_stamp(t_ns)
        msg.header.frame_id = "imu_link"
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = map(float, w)
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = map(
            float, a)
        n = self.node.counters.imu + self.node.counters.bad_imu
        self.pub_imu.publish(msg)
        return self.wait(lambda: self.node.counters.imu + self.node.counters.bad_imu > n)

    def send_vo(self, t_ns: int, p: np.ndarray, q: np.ndarray) -> bool:
        msg = PoseWithCovarianceStamped()
        msg.header.stamp = ns_to_stamp(t_ns)
        msg.header.frame_id = "vo"
        pp, o = msg.pose.pose.position, msg.pose.pose.orientation
        pp.x, pp.y, pp.z = map(float, p)
        o.w, o.x, o.y, o.z = map(float, q)
        n = self.node.counters.vo + self.node.counters.bad_vo
        self.pub_vo.publish(msg)
        return self.wait(lambda: self.node.counters.vo + self.node.counters.bad_vo > n)

    def play(self, inputs: FusionInputs, until_s: float | None = None) -> None:
        vo, imu = inputs.vo, inputs.imu
        t0 = int(imu.t_ns[0])
        j = 0
        for t, w, a in zip(imu.t_ns.tolist(), imu.w, imu.a):
            if until_s is not None and (t - t0) * 1e-9 > until_s:
                break
            while j < len(vo) and vo.t_ns[j] <= t:
                assert self.send_vo(int(vo.t_ns[j]), vo.p[j], vo.q[j])
                j += 1
            assert self.send_imu(t, w, a)

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        self.helper.destroy_node()


def test_odometry_scale_and_diagnostics(context: Context, sim_drive: FusionInputs) -> None:
    rig = Rig(context, sim_drive)
    try:
        rig.play(sim_drive)
        ok = rig.wait(lambda: len(rig.diag) > 0 and len(rig.scale) > 10, 3.0)
        assert ok, (len(rig.diag), len(rig.scale), rig.node.pipeline.phase, rig.node.counters)
        # odometry at IMU rate once initialised, valid quaternions, covariances, frame ids
        n_imu = rig.node.counters.imu
        assert len(rig.odom) > 0.8 * n_imu * 0.85
        for m in rig.odom[::200]:
            assert m.header.frame_id == "odom" and m.child_frame_id == "base_link"
            o = m.pose.pose.orientation
            assert abs(np.linalg.norm([o.w, o.x, o.y, o.z]) - 1.0) < 1e-9
            pc = np.array(m.pose.covariance).reshape(6, 6)
            np.testing.assert_allclose(pc, pc.T, atol=1e-12)
            assert np.all(np.linalg.eigvalsh(pc) > 0.0)
            assert np.all(np.linalg.eigvalsh(np.array(m.twist.covariance).reshape(6, 6)) > 0)
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in rig.odom]
        assert all(b > a for a, b in itertools.pairwise(stamps))
        # the scale converges; the diagnostic says so
        last = rig.scale[-1].vector
        assert abs(last.x / 2.5 - 1.0) < 0.03 and last.y < 0.05 * last.x and last.z == 1.0
        # a diagnostic published now, after the whole drive (a periodic one from before would
        # count less, the more so the busier the machine: 288 updates once)
        status = rig.fresh_diagnostics().status[0]
        assert status.level == DiagnosticStatus.OK
        values = {kv.key: kv.value for kv in status.values}
        assert values["converged"] == "true"
        assert int(values["updates"]) == rig.node.pipeline.stats.updates > 350  # of 400 poses
        assert 150.0 < float(values["imu_rate_hz"]) < 250.0
        # the VO's clock offset, estimated by default: the simulated VO is on time, so 0
        # within 3 sigma, sigma below its 0.05 s prior
        td, sd = (float(v) for v in values["time_offset_estimate_s"].split(" +- "))
        assert abs(td) < 3.0 * sd and 0.0 < sd < 0.05
        # the innovation split up, as vio_fuse's metrics.json has it: the default R (0.1 m x
        # lambda 2.5, 0.05 rad) is wider than the simulated VO's 0.02 m, 0.003 rad
        sqrt_r = [float(v) for v in values["innovation_sqrt_R"].split()]
        rms = [float(v) for v in values["innovation_rms"].split()]
        assert len(sqrt_r) == len(rms) == 6
        assert sqrt_r[3:] == pytest.approx([0.05] * 3) and max(rms[3:]) < 0.01
        assert 0.0 < float(values["nis_rotation_mean"]) < float(values["nis_mean"]) < 3.0
    finally:
        rig.close()


def test_a_wrong_initial_scale_is_rechecked_and_the_node_keeps_publishing(
        context: Context, sim_drive: FusionInputs) -> None:
    """
    lambda0 at half the truth: odometry stays in order and lambda ends right.

    Without the start window's refinement the re-check restarts the filter; with it (the
    default) there is nothing left to restart.
    """
    for refine, restarts in ((False, "1"), (True, "0")):
        _wrong_initial_scale_run(context, sim_drive, refine, restarts)


def _wrong_initial_scale_run(context: Context, sim_drive: FusionInputs, refine: bool,
                             restarts: str) -> None:
    rig = Rig(context, sim_drive, [Parameter("init.initial_scale", value=1.25),
                                   Parameter("init.refine_configured_scale", value=refine)])
    try:
        rig.play(sim_drive)
        assert rig.wait(lambda: len(rig.scale) > 10, 3.0)
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in rig.odom]
        assert len(stamps) > 1000 and all(b > a for a, b in itertools.pairwise(stamps))
        assert abs(rig.scale[-1].vector.x / 2.5 - 1.0) < 0.03
        values = {kv.key: kv.value for kv in rig.fresh_diagnostics().status[0].values}
        assert values["scale_restarts"] == restarts, refine
    finally:
        rig.close()


def test_bad_messages_are_counted_and_the_node_survives(context: Context,
                                                        sim_drive: FusionInputs) -> None:
    rig = Rig(context, sim_drive)
    try:
        rig.play(sim_drive, until_s=8.0)
        c = rig.node.counters
        t = int(rig.node.pipeline._last_imu_ns or 0)
        g = np.array([0.0, 0.0, 9.81])
        assert rig.send_imu(t + 5_000_000, np.array([np.nan, 0, 0]), g)  # NaN
        assert rig.send_imu(t - 1_000_000, np.zeros(3), g)  # stamp going back
        assert rig.send_imu(t, np.zeros(3), g)  # duplicate stamp
        assert c.bad_imu == 3
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert "header.stamp" in values["last_error"] and "does not increase" in \
            values["last_error"]
        assert rig.send_imu(t + 2_000_000, np.array([0.0, 0.0, 1e300]), g)  # no IMU measures it
        assert c.bad_imu == 4
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert "angular rate 1e+300 rad/s beyond 100 rad/s" in values["last_error"]
        assert rig.send_vo(t, np.array([np.inf, 0, 0]), np.array([1.0, 0, 0, 0]))
        assert rig.send_vo(t, np.zeros(3), np.array([2.0, 0, 0, 0]))
        assert c.bad_vo == 2
        n = len(rig.odom)
        assert rig.send_imu(t + 100_000_000, np.zeros(3), g)  # a 100 ms gap
        assert c.imu_gaps == 1
        assert rig.wait(lambda: len(rig.odom) > n)  # still publishing
        status = rig.node.diagnostic_status()
        values = {kv.key: kv.value for kv in status.values}
        assert values["bad_imu_messages"] == "4" and values["bad_vo_messages"] == "2"
        assert "vo_pose" in values["last_error"]
    finally:
        rig.close()


@pytest.mark.parametrize(("param", "value", "text"), [
    ("filter.vo_sigma_p", -1.0, "parameter filter.vo_sigma_p"),
    ("camera.T_BS", [1.0, 2.0], "parameter camera.T_BS"),
    ("camera.T_BS", [1.0, 0.0, 0.0, 500.0, 0.0, 1.0, 0.0, 0.0,
                     0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
     "parameter camera.T_BS: translation of 500 m"),
    ("vo_source", "orb_slam", "parameter vo_source"),
    ("image_transport", "theora", "parameter image_transport"),
    ("mono16_bits", 8, "parameter mono16_bits"),
    ("camera.intrinsics", [1.0, 2.0], "parameter camera.intrinsics"),
    ("camera.resolution", [0, 600], "parameter camera.resolution"),
    ("image_queue_size", 0, "parameter image_queue_size"),
    ("odometry_rate_hz", -5.0, "parameter odometry_rate_hz"),
    ("imu.gyro_noise_density", 0.0, "parameter imu.gyro_noise_density"),
])
def test_invalid_parameters_fail_at_start_up(context: Context, param: str, value: object,
                                             text: str) -> None:
    with pytest.raises(OptionsError, match=text.replace(".", r"\.")):
        VioNode(context=context, parameter_overrides=[Parameter(param, value=value)])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_clean_shutdown_on_signals(sig: signal.Signals) -> None:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "vio_ros.ros.node_main"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(2.0)  # a separate process: nothing to poll for but its start-up
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err


def test_twenty_stops_at_random_moments_are_clean() -> None:
    """SIGINT or SIGTERM from 0.2 s after the start on: imports, construction, spin."""
    rng = np.random.default_rng(14)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    delays = rng.uniform(0.2, 3.0, 20)
    sigs = [signal.SIGINT if k % 2 == 0 else signal.SIGTERM for k in range(20)]
    bad: list[str] = []
    for batch in range(0, 20, 4):  # four processes at a time
        procs = [subprocess.Popen([sys.executable, "-m", "vio_ros.ros.node_main"], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for _ in range(4)]
        start = time.monotonic()
        order = sorted(range(4), key=lambda i: delays[batch + i])
        try:
            for i in order:
                time.sleep(max(0.0, start + delays[batch + i] - time.monotonic()))
                procs[i].send_signal(sigs[batch + i])
            for i, proc in enumerate(procs):
                _, err = proc.communicate(timeout=20)
                if proc.returncode != 0 or "Traceback" in err:
                    bad.append(f"{sigs[batch + i].name} at {delays[batch + i]:.2f} s: exit "
                               f"{proc.returncode}: {err[-300:]}")
        finally:
            for proc in procs:
                proc.kill()
    assert not bad, "\n".join(bad)


_SLOW_NODE_MODULE = """
import sys, time
from pathlib import Path
print("import started", flush=True)
try:  # stands in for numpy/OpenCV/rclpy loading; OpenCV's loader has bare excepts like this
    time.sleep(1.5)
except:
    pass
Path(sys.argv[1]).write_text("import finished")

def start(argv):
    from vio_ros.ros.parameters import init_ros
    failed = init_ros(argv, "stand-in")
    return failed if failed is not None else "an executor"

def run(executor, stop_grace_s=None):
    import rclpy
    deadline = time.monotonic() + 5.0  # rclpy's handler shuts the context down on its thread
    while rclpy.ok() and time.monotonic() < deadline:
        time.sleep(0.01)
    print("node ran" if rclpy.ok() else "stopped", flush=True)
    rclpy.try_shutdown()
    return 0
"""

_SLOW_IMPORT_RUNNER = """
import importlib.abc, importlib.util, sys

class SlowNode(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "vio_ros.ros.vio_node":
            return importlib.util.spec_from_file_location(name, sys.argv[2])
        return None

sys.meta_path.insert(0, SlowNode())
from vio_ros.ros import node_main
sys.exit(node_main.main([]))
"""


def _stop_a_stand_in(tmp_path: Path, module_text: str, arg: str, first_line: str,
                     sig: signal.Signals) -> tuple[int, str, str]:
    """Run node_main on a stand-in vio_node; signal it once it prints ``first_line``."""
    module = tmp_path / "stand_in_vio_node.py"
    module.write_text(module_text)
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_IMPORT_RUNNER, arg, str(module)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1",
                                     ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == first_line
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    return proc.returncode, out, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_during_the_imports_waits_for_them_then_exits_0(
        tmp_path: Path, sig: signal.Signals) -> None:
    """
    A signal while the node's modules load is taken after they have loaded, not inside them.

    An exception raised inside a C extension's initialisation became ``ImportError:
    initialization failed`` with a traceback and exit 1, and one raised inside a bare
    ``except:`` (OpenCV's loader has two) was swallowed, so the node started and ran on. A
    slow stand-in for vio_node with such a block: the import is not interrupted, and the stop
    is taken right after it (the node never runs).
    """
    marker = tmp_path / "imported"
    code, out, err = _stop_a_stand_in(tmp_path, _SLOW_NODE_MODULE, str(marker), "import started",
                                      sig)
    assert code == 0, err
    assert "Traceback" not in err
    assert marker.read_text() == "import finished"  # the import was not cut short
    assert out.splitlines()[-1] == "stopped"  # ... and the stop was taken, by rclpy, after it


_DEL_DURING_STOP_MODULE = """
import time

class SlowToDie:
    def __del__(self):
        print("in __del__", flush=True)
        time.sleep(1.0)  # the stop arrives here

def start(argv):
    from vio_ros.ros.parameters import init_ros
    failed = init_ros(argv, "stand-in")
    return failed if failed is not None else "an executor"

def run(executor, stop_grace_s=None):
    import rclpy
    thing = SlowToDie()
    del thing
    deadline = time.monotonic() + 5.0
    while rclpy.ok() and time.monotonic() < deadline:
        time.sleep(0.01)
    print("node ran on" if rclpy.ok() else "stopped", flush=True)
    rclpy.try_shutdown()
    return 0
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_inside_a_destructor_is_taken_by_rclpy_without_a_traceback(
        tmp_path: Path, sig: signal.Signals) -> None:
    """
    A stop once rclpy has its handlers raises nothing in Python; rclpy's handler stops the node.

    rclpy's handler calls the Python one after it. When that raised ``SystemExit`` and the
    main thread was inside a ``__del__`` or a weakref callback, Python printed "Exception
    ignored ... Traceback" (1 of 20 random stops in a CI run).
    """
    code, out, err = _stop_a_stand_in(tmp_path, _DEL_DURING_STOP_MODULE, "unused", "in __del__",
                                      sig)
    assert code == 0, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert out.splitlines()[-1] == "stopped"


_HANGING_STOP_RUNNER = """
import sys, threading, rclpy
from vio_ros.ros import vio_node

def stuck_destroy(self):
    threading.Event().wait()  # a teardown that never ends

vio_node.VioNode.destroy_node = stuck_destroy
rclpy.spin = lambda node, executor=None: None  # the spin ends at once, as after a stop
sys.exit(vio_node.main([], stop_grace_s=1.0))
"""


_STOP_AFTER_BUILD_RUNNER = """
import sys, rclpy
from vio_ros.ros import vio_node

built = vio_node.VioNode.__init__

def build_then_stop(self, *args, **kwargs):
    built(self, *args, **kwargs)
    rclpy.shutdown()  # a stop right after the node is built, before its spin

vio_node.VioNode.__init__ = build_then_stop
sys.exit(vio_node.main([]))
"""


def test_a_stop_between_building_and_spinning_is_quiet() -> None:
    """
    A stop just before the spin ends the process with 0 and no traceback.

    ``rclpy.spin`` built its executor then, on the shut-down context; rclpy's
    ``Executor.__init__`` raised half-way and its ``__del__`` printed "Exception ignored ...
    AttributeError" (1 of 12 stops 2 s after the start, under load).
    """
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    res = subprocess.run([sys.executable, "-c", _STOP_AFTER_BUILD_RUNNER], env=env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "Exception ignored" not in res.stderr, res.stderr


def test_a_stop_that_hangs_ends_the_process_with_every_threads_traceback() -> None:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    start = time.monotonic()
    res = subprocess.run([sys.executable, "-c", _HANGING_STOP_RUNNER], env=env,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 1
    assert "stuck_destroy" in res.stderr  # where it hung, from faulthandler's dump
    assert time.monotonic() - start < 15.0


@pytest.mark.parametrize(("ros_args", "says"), [
    (["--no-such-flag"], "unknown ROS arguments ['--no-such-flag']"),
    (["-p"], "trailing -p flag"),
    (["-p", "a:=[1,"], "'-p a:=[1,'"),
    (["--params-file", "/no/such/params.yaml"], "/no/such/params.yaml"),
])
def test_bad_ros_arguments_exit_2_with_one_line(ros_args: list[str], says: str) -> None:
    """Give rcl's argument errors in one line naming the argument, not rclpy's traceback."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    res = subprocess.run([sys.executable, "-m", "vio_ros.ros.node_main", "--ros-args", *ros_args],
                         env=env, capture_output=True, text=True, timeout=20)
    assert res.returncode == 2, res.stderr
    line = next(x for x in res.stderr.splitlines() if x.startswith("vio_node: error:"))
    assert says in line and " at /" not in line  # rcl's C source positions left out
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("override", ["use_camera_info:=maybe", "vo_source:=5",
                                      "camera.T_BS:=abc", "camera.resolution:=abc"])
def test_a_parameter_of_the_wrong_type_exits_2_with_one_line(override: str) -> None:
    """Give rclpy's type check of a statically typed parameter as one line (it was a traceback)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    res = subprocess.run([sys.executable, "-m", "vio_ros.ros.node_main", "--ros-args", "-p",
                          override], env=env, capture_output=True, text=True, timeout=20)
    assert res.returncode == 2, res.stderr
    name = override.split(":=")[0]
    assert f"vio_node: error: Trying to set parameter '{name}'" in res.stderr
    assert "Traceback" not in res.stderr


def test_a_misspelt_parameter_is_warned_of() -> None:
    """Name the overrides no parameter is declared for (rclpy ignores them silently)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "vio_ros.ros.node_main", "--ros-args", "-p",
                             "filter.vo_sigmap:=0.2", "-p", "filter.vo_sigma_p:=0.2"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    out = proc.stdout
    assert out is not None
    reader = threading.Thread(target=lambda: lines.extend(iter(out.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 10.0
        while not any("not known" in x for x in lines) and time.monotonic() < deadline:
            time.sleep(0.05)  # a separate process: its output is all there is to poll
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
        reader.join(timeout=5)
    finally:
        proc.kill()
    warned = [x for x in lines if "not known to vio_node" in x]
    assert len(warned) == 1 and "ignored: filter.vo_sigmap " in warned[0]
    assert "vo_sigma_p" not in warned[0]  # the known one is not named
    assert proc.returncode == 0


def test_bad_parameter_exits_2_with_one_line() -> None:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    res = subprocess.run([sys.executable, "-m", "vio_ros.ros.vio_node", "--ros-args", "-p",
                          "filter.vo_sigma_p:=-1.0"], env=env, capture_output=True, text=True,
                         timeout=20)
    assert res.returncode == 2 and "parameter filter.vo_sigma_p" in res.stderr
    assert "Traceback" not in res.stderr


def test_use_sim_time_follows_clock(context: Context, sim_drive: FusionInputs) -> None:
    from rosgraph_msgs.msg import Clock

    rig = Rig(context, sim_drive, [Parameter("use_sim_time", value=True)])
    try:
        pub = rig.helper.create_publisher(Clock, "/clock", 10)
        assert rig.wait(lambda: pub.get_subscription_count() > 0, 5.0)
        pub.publish(Clock(clock=ns_to_stamp(1_234_000_000_000)))
        assert rig.wait(lambda: rig.node.get_clock().now().nanoseconds == 1_234_000_000_000)
        assert rig.fresh_diagnostics().header.stamp.sec == 1234
    finally:
        rig.close()


class ImageRig(Rig):
    """Node under test with its internal VO + a helper publishing IMU, images and camera_info."""

    WAIT_S = 3.0

    def __init__(self, ctx: Context, ds: EurocDataset,
                 overrides: list[Parameter] | None = None, compressed: str = "") -> None:
        """``compressed``: "" (sensor_msgs/Image), ".png" or ".jpg" (CompressedImage)."""
        cam = ds.camera
        params = [Parameter("camera.T_BS", value=[float(v) for v in cam.T_BS.reshape(-1)]),
                  Parameter("camera.intrinsics", value=[float(v) for v in cam.intrinsics]),
                  Parameter("camera.resolution", value=list(cam.resolution)),
                  Parameter("imu.rate_hz", value=200.0), *(overrides or [])]
        if compressed:
            params.append(Parameter("image_transport", value="compressed"))
        self.compressed = compressed
        self.ds = ds
        self.node = VioNode(context=ctx, parameter_overrides=params)
        self.helper = Node("vio_test_image_helper", context=ctx)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.helper)
        self.pub_imu = self.helper.create_publisher(Imu, "imu", 50)
        self.pub_img = self.helper.create_publisher(
            CompressedImage if compressed else Image,
            "image/compressed" if compressed else "image", qos_profile_sensor_data)
        self.odom: list[Odometry] = []
        self.helper.create_subscription(Odometry, "odometry", self.odom.append, 100)
        deadline = time.monotonic() + 5.0
        while (self.pub_imu.get_subscription_count() == 0
               or self.pub_img.get_subscription_count() == 0) and time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.01)

    def send_image(self, t_ns: int, img: np.ndarray, encoding: str = "mono8") -> bool:
        msg: Image | CompressedImage
        if self.compressed:
            import cv2

            ok, buf = cv2.imencode(self.compressed, img)
            assert ok
            msg = CompressedImage()
            msg.format = self.compressed[1:]
            msg.data = buf.tobytes()
        else:
            msg = Image()
            msg.height, msg.width = img.shape[:2]
            msg.encoding = encoding
            msg.step = img.shape[1] * (img.shape[2] if img.ndim == 3 else 1) * img.itemsize
            msg.data = img.tobytes()
        msg.header.stamp = ns_to_stamp(t_ns)
        msg.header.frame_id = "camera"
        c = self.node.counters
        n = c.images + c.bad_images
        self.pub_img.publish(msg)
        return self.wait(lambda: c.images + c.bad_images > n)

    def play_images(self, until_s: float | None = None, black: set[int] | None = None) -> None:
        ds = self.ds
        imu = ds.imu
        j = 0
        for k, t in enumerate(ds.frame_ns):
            if until_s is not None and (t - ds.frame_ns[0]) * 1e-9 > until_s:
                break
            while j < len(imu) and imu.t_ns[j] <= t:
                assert self.send_imu(int(imu.t_ns[j]), imu.w[j], imu.a[j])
                j += 1
            img = ds.image(k)
            assert self.send_image(t, np.zeros_like(img) if black and k in black else img)
            worker = self.node.worker
            assert worker is not None
            # let the VO thread finish this frame, as a real-time stream would allow
            assert self.wait(lambda w=worker: w.pending() == 0 and
                             w.processed + w.errors + w.dropped >= self.node.counters.images)
            self.wait(lambda: False, 0.0)


def test_odometry_without_gaps_while_the_vo_cannot_start(context: Context,
                                                         rendered_drive: Path) -> None:
    """Black frames (no VO): IMU dead reckoning after the standstill, covariance growing."""
    ds = read_euroc_dataset(rendered_drive)
    rig = ImageRig(context, ds, [Parameter("vo_init_warn_s", value=3.0),
                                 Parameter("odometry_rate_hz", value=50.0)])
    try:
        imu = ds.imu
        black = np.zeros((ds.camera.resolution[1], ds.camera.resolution[0]), np.uint8)
        j = 0
        for t in ds.frame_ns:
            while j < len(imu) and imu.t_ns[j] <= t:
                assert rig.send_imu(int(imu.t_ns[j]), imu.w[j], imu.a[j])
                j += 1
            assert rig.send_image(t, black)
        while j < len(imu):
            assert rig.send_imu(int(imu.t_ns[j]), imu.w[j], imu.a[j])
            j += 1
        rig.wait(lambda: False, 0.2)
        node = rig.node
        assert node.pipeline.phase is not Phase.RUNNING and node.pipeline.dead_reckoning
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                           for m in rig.odom])
        assert (stamps[0] - imu.t_ns[0]) * 1e-9 < 1.0
        assert (imu.t_ns[-1] - stamps[-1]) * 1e-9 < 0.1
        assert np.max(np.diff(stamps)) * 1e-9 <= 0.5  # no gap, through standstill and motion
        motion = node.pipeline.motion_ns
        assert motion is not None
        var = np.array([m.pose.covariance[0] + m.pose.covariance[7] for m in rig.odom])
        after = var[stamps > motion]
        assert len(after) > 100 and np.all(np.diff(after) >= -1e-12) and after[-1] > after[0]
        status = node.diagnostic_status()
        assert "dead reckoning" in status.message
        assert {kv.key: kv.value for kv in status.values}["filter_state"] == "dead_reckoning"
        assert node._vo_warned  # told once what the VO sees
    finally:
        rig.close()


def test_internal_vo_gives_metric_odometry_from_images(context: Context,
                                                       rendered_drive: Path) -> None:
    ds = read_euroc_dataset(rendered_drive)
    rig = ImageRig(context, ds)
    try:
        rig.play_images()
        assert rig.wait(lambda: rig.node.counters.vo > 100, 5.0)
        node = rig.node
        assert node.pipeline.phase is Phase.RUNNING
        assert node.worker is not None and node.worker.errors == 0
        # odometry during the standstill (zero-velocity hold) and at IMU rate once running
        t = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in rig.odom])
        assert (t[0] - ds.imu.t_ns[0]) * 1e-9 < 1.0
        init_ns = node.pipeline.init_ns
        assert init_ns is not None
        after_init = int(np.sum(ds.imu.t_ns > init_ns))
        assert np.sum(t > init_ns) >= 0.95 * after_init
        # metric: the fused positions match the truth without any scale correction
        p = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
                      for m in rig.odom])
        keep = t >= init_ns
        assert ds.gt is not None
        g = ds.gt.interpolate(t[keep]).p
        al = umeyama(p[keep], g, with_scale=False)
        path = float(np.sum(np.linalg.norm(np.diff(g, axis=0), axis=1)))
        assert ate_rms(p[keep], g, al) < 0.03 * path, (ate_rms(p[keep], g, al), path)
        # the distance driven over the last 8 s against the truth's (issue 14: within 10 %;
        # 2.0 % measured: 81.9 m against 80.3 m)
        last8 = t >= t[-1] - 8 * 10**9
        step = max(1, int(np.sum(last8)) // 80)  # ~0.1 s steps: the noise does not add up
        d_odom = float(np.sum(np.linalg.norm(np.diff(p[last8][::step], axis=0), axis=1)))
        g8 = ds.gt.interpolate(t[last8][::step]).p
        d_true = float(np.sum(np.linalg.norm(np.diff(g8, axis=0), axis=1)))
        assert d_true > 20.0 and abs(d_odom / d_true - 1.0) < 0.10, (d_odom, d_true)
        status = node.diagnostic_status()
        values = {kv.key: kv.value for kv in status.values}
        assert values["vo_state"] == "tracking" and values["dropped_frames"] == "0"
        assert int(values["updates"]) > 100
        # a latency for every VO update after the start, delayed ones included (speed: make bench)
        frames_after = int(np.sum(np.asarray(ds.frame_ns) > init_ns))
        assert int(values["latency_samples"]) >= 0.95 * frames_after, (values, frames_after)
        lat = [float(values[f"image_to_odometry_latency_ms_{k}"]) for k in ("p50", "p95", "p99")]
        assert 0.0 < lat[0] <= lat[1] <= lat[2] < 1000.0
        assert float(values["sigma_lambda"]) < 0.1 * float(values["lambda"])
        assert values["mean_lambda"] == values["sigma_mean_lambda"] == "nan"  # no wander model
    finally:
        rig.close()


def test_a_frozen_external_vo_is_coasted_through(context: Context,
                                                 sim_drive: FusionInputs) -> None:
    """2 s of a VO stuck at one pose on the vo_pose topic: gated, counted, no re-anchor."""
    import dataclasses

    from vio_ros.core.trajectory import Trajectory

    vo = sim_drive.vo
    i0 = len(vo) // 2
    p = vo.p.copy()
    p[i0:i0 + 20] = p[i0 - 1]
    frozen = dataclasses.replace(sim_drive, vo=Trajectory(vo.t_ns, p, vo.q))
    rig = Rig(context, frozen)
    try:
        rig.play(frozen)
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert values["faulty_vo_runs"] == "1" and values["reanchors"] == "0", values
        assert "not following the motion" in values["last_error"] and "faulty_vo_runs 1" in \
            values["last_error"], values
        assert abs(float(values["lambda"]) / 2.5 - 1.0) < 0.02, values
    finally:
        rig.close()


def test_black_frames_lose_the_map_and_the_node_finds_it_again(context: Context,
                                                               rendered_drive: Path) -> None:
    """Three black frames mid-drive: the VO (in its process) finds its map; no re-anchor."""
    ds = read_euroc_dataset(rendered_drive)
    rig = ImageRig(context, ds)
    try:
        cut = int(0.72 * len(ds.frame_ns))
        rig.play_images(black={cut, cut + 1, cut + 2})
        node = rig.node
        assert node.pipeline.phase is Phase.RUNNING
        values = {kv.key: kv.value for kv in node.diagnostic_status().values}
        assert values["vo_lost"] == "1" and values["vo_relocalizations"] == "1", values
        assert values["vo_reinitializations"] == "0" and values["reanchors"] == "0", values
        assert values["faulty_vo_runs"] == "0", values
        assert values["vo_state"] == "tracking"
        # odometry through the blackout, without a gap
        t = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in rig.odom])
        gap = (t > ds.frame_ns[cut - 5]) & (t < ds.frame_ns[cut + 8])
        assert np.max(np.diff(t[gap])) * 1e-9 <= 0.05
    finally:
        rig.close()


def test_bad_images_are_counted_and_the_node_survives(context: Context,
                                                      rendered_drive: Path) -> None:
    ds = read_euroc_dataset(rendered_drive)
    rig = ImageRig(context, ds)
    try:
        rig.play_images(until_s=1.0)
        c = rig.node.counters
        t = ds.frame_ns[40]
        img = ds.image(40)
        assert rig.send_image(t, img[:100])  # mis-sized
        assert rig.send_image(t, np.zeros((600, 800, 2), np.uint8), "yuv422")  # encoding
        assert rig.send_image(ds.frame_ns[0], img)  # stamp going back
        msg = Image()
        msg.header.stamp = ns_to_stamp(t)
        msg.height, msg.width, msg.encoding, msg.step = 600, 800, "mono8", 800
        msg.data = bytes(100)  # too little data
        n = c.bad_images
        rig.pub_img.publish(msg)
        assert rig.wait(lambda: c.bad_images > n)
        assert c.bad_images == 4
        # every accepted encoding goes through
        rgb = np.repeat(img[:, :, None], 3, axis=2)
        assert rig.send_image(t, rgb, "rgb8")
        assert rig.send_image(t + 1, np.ascontiguousarray(rgb[:, :, ::-1]), "bgr8")
        assert rig.send_image(t + 2, (img.astype(np.uint16) << 8), "mono16")
        assert c.bad_images == 4 and c.images >= 23
        assert rig.send_image(t + 2, img)  # the same stamp again: a duplicate
        assert c.bad_images == 5
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert values["bad_images"] == "5" and "does not increase" in values["last_error"]
    finally:
        rig.close()


def test_compressed_images_track_as_raw_ones_do(context: Context, rendered_drive: Path) -> None:
    """PNG frames on image/compressed (image_transport: compressed): the same VO poses as raw."""
    ds = read_euroc_dataset(rendered_drive)
    # no gyro prior, so that a VO here given the raw frames must match the node's to the bit
    rig = ImageRig(context, ds, [Parameter("use_gyro_prior", value=False)], compressed=".png")
    vo_poses: list[PoseWithCovarianceStamped] = []
    rig.helper.create_subscription(PoseWithCovarianceStamped, "/vio_node/vo_pose",
                                   vo_poses.append, 100)
    try:
        rig.play_images(until_s=10.0)
        rig.wait(lambda: False, 0.2)
        node = rig.node
        assert node.pipeline.phase is Phase.RUNNING
        c = node.counters
        n = int(np.sum((np.asarray(ds.frame_ns) - ds.frame_ns[0]) * 1e-9 <= 10.0))
        assert c.bad_images == 0 and c.images == n
        # PNG is lossless: the node's VO poses are those of a VO given the raw frames
        vo = VisualOdometry(node.camera, node.options.vo)
        want = {}
        for k in range(n):  # as the node's VO: each keyframe's mapping after its pose
            res = vo.process(ds.image(k), ds.frame_ns[k], defer_mapping=True)
            if res.state is VoState.TRACKING and res.T_VC is not None:
                want[int(ds.frame_ns[k])] = res.T_VC[:3, 3]
        got = {}
        for m in vo_poses:
            p = m.pose.pose.position
            got[stamp_to_ns(m.header.stamp)] = np.array([p.x, p.y, p.z])
        common = sorted(set(got) & set(want))
        assert len(want) > 100 and len(common) >= 0.9 * len(want), (len(common), len(want))
        err = max(float(np.linalg.norm(got[t] - want[t])) for t in common)
        assert err < 1e-6, err
        # a JPEG frame decodes too; bytes that are no image are counted, naming the topic
        rig.compressed = ".jpg"
        t = int(ds.frame_ns[n])
        assert rig.send_image(t, ds.image(n)) and c.bad_images == 0 and c.images == n + 1
        msg = CompressedImage()
        msg.header.stamp = ns_to_stamp(t + 1)
        msg.format = "png"
        msg.data = b"\x89PNG\r\n\x1a\n broken"
        rig.pub_img.publish(msg)
        assert rig.wait(lambda: c.bad_images == 1)
        values = {kv.key: kv.value for kv in node.diagnostic_status().values}
        assert "image/compressed: data:" in values["last_error"], values
    finally:
        rig.close()


def test_mono16_bits_and_the_dark_mono16_warning(context: Context) -> None:
    """12-bit values in mono16: taken with mono16_bits 12; with 16 the node warns once."""
    grey = np.random.default_rng(2).integers(0, 256, (4, 6)).astype(np.uint8)
    msg = Image(height=4, width=6, encoding="mono16", step=12)
    msg.data = (grey.astype(np.uint16) << 4).astype("<u2").tobytes()
    node = VioNode(context=context, parameter_overrides=[Parameter("mono16_bits", value=12)])
    try:
        assert np.array_equal(node._mono16_checked(msg)[1], grey)
        assert not node._dark_mono16_warned
    finally:
        node.destroy_node()
    node = VioNode(context=context)
    try:
        assert node._mono16_checked(msg)[1].max() <= 15 and node._dark_mono16_warned
    finally:
        node.destroy_node()


def _camera_info(ds: EurocDataset) -> CameraInfo:
    """Build a CameraInfo with the dataset camera's size and K (no distortion set)."""
    info = CameraInfo()
    info.width, info.height = ds.camera.resolution
    fx, fy, cx, cy = ds.camera.intrinsics
    info.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    return info


def test_camera_info_sets_the_intrinsics(context: Context, rendered_drive: Path) -> None:
    ds = read_euroc_dataset(rendered_drive)
    rig = ImageRig(context, ds, [Parameter("camera.intrinsics", value=[500.0, 500.0, 1.0, 1.0]),
                                 Parameter("camera.resolution", value=[640, 480])])
    try:
        pub = rig.helper.create_publisher(CameraInfo, "camera_info", qos_profile_sensor_data)
        assert rig.wait(lambda: pub.get_subscription_count() > 0, 5.0)
        info = _camera_info(ds)
        fx = ds.camera.intrinsics[0]
        info.d = [0.0] * 5
        info.distortion_model = "plumb_bob"
        pub.publish(info)
        assert rig.wait(lambda: rig.node.counters.camera_info == 1)
        assert rig.node.camera.width == 800 and abs(rig.node.camera.K[0, 0] - fx) < 1e-9
        assert rig.send_image(ds.frame_ns[0], ds.image(0))
        assert rig.node.counters.images == 1
        worker = rig.node.worker
        assert worker is not None
        proc = rig.node.vo_process  # the default: the VO in a child process of its own
        assert proc is not None and worker.vo is proc and proc.alive()
        assert rig.wait(lambda: worker.processed + worker.errors >= 1, 10.0)
        assert worker.errors == 0 and proc.stats.frames == 1 and proc.cpu_s > 0.0
        assert proc.camera.width == 800 and proc.camera.K[0, 0] == fx  # camera_info's camera
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert values["vo_process"].startswith("running, 0 restarts")
    finally:
        rig.close()
    assert not worker.alive()  # destroy_node stopped and joined the VO thread
    assert not proc.alive()  # ... and ended the VO's process


def test_a_vo_process_that_cannot_start_leaves_the_vo_on_a_thread(
        context: Context, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "executable", "/bin/false")  # the child ends at once
    node = VioNode(context=context)
    try:
        assert node.vo_process is None  # said at ERROR, and the node runs on
        values = {kv.key: kv.value for kv in node.diagnostic_status().values}
        assert values["vo_process"] == "off"
    finally:
        node.destroy_node()


def test_vo_process_false_runs_the_vo_on_a_thread_of_the_node(
        context: Context, rendered_drive: Path) -> None:
    ds = read_euroc_dataset(rendered_drive)
    rig = ImageRig(context, ds, [Parameter("vo_process", value=False)])
    try:
        rig.play_images(until_s=3.0)
        worker = rig.node.worker
        assert rig.node.vo_process is None and worker is not None
        assert isinstance(worker.vo, VisualOdometry) and worker.stats.frames > 50
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert values["vo_process"] == "off"
    finally:
        rig.close()
    assert not worker.alive()


def test_equidistant_camera_info_and_the_time_offset(
        context: Context, rendered_drive: Path) -> None:
    """A fisheye camera_info is taken whole; an unknown model is refused naming the field."""
    ds = read_euroc_dataset(rendered_drive)
    rig = ImageRig(context, ds, [Parameter("time_offset_s", value=0.025)])
    try:
        pub = rig.helper.create_publisher(CameraInfo, "camera_info", qos_profile_sensor_data)
        assert rig.wait(lambda: pub.get_subscription_count() > 0, 5.0)
        info = _camera_info(ds)
        info.distortion_model = "omni"
        info.d = [0.01, 0.0, 0.0, 0.0]
        n = rig.node.counters.bad_images
        pub.publish(info)
        assert rig.wait(lambda: rig.node.counters.bad_images > n)
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert "distortion_model" in values["last_error"] and "omni" in values["last_error"]
        info.distortion_model = "equidistant"
        pub.publish(info)
        assert rig.wait(lambda: rig.node.counters.camera_info == 1)
        assert rig.node.camera.model == "equidistant"
        assert rig.node.camera.distortion.tolist() == [0.01, 0.0, 0.0, 0.0]
        assert rig.send_image(ds.frame_ns[0], ds.image(0))
        assert rig.node._last_image_ns == ds.frame_ns[0] + 25_000_000  # on the IMU clock
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert values["time_offset_s"] == "0.025000"
        assert values["time_offset_estimate_s"] == "nan"  # estimated; the filter has not started
        assert values["camera_distortion_model"] == "equidistant"
        assert float(values["camera_fx"]) == pytest.approx(ds.camera.intrinsics[0])
        assert len(values["R_IC_rotvec_rad"].split()) == 3
    finally:
        rig.close()


def test_vo_worker_drops_the_oldest_frame_and_keeps_the_rotation() -> None:
    from vio_ros.core.geometry import so3_exp
    from vio_ros.core.vo.worker import VoWorker

    class SlowVo:
        def __init__(self) -> None:
            self.seen: list[tuple[int, np.ndarray | None]] = []
            self.gyro: list[GyroRotation | None] = []

        def process(self, image: np.ndarray, t_ns: int, R: np.ndarray | None,
                    defer_mapping: bool = False, gyro: GyroRotation | None = None) -> VoResult:
            time.sleep(0.05)
            self.seen.append((t_ns, R))
            self.gyro.append(gyro)
            return VoResult(t_ns, VoState.INITIALIZING, -1)

        def flush(self) -> None:
            pass

    vo = SlowVo()
    w = VoWorker(vo, queue_size=1)  # type: ignore[arg-type]
    Rz = so3_exp(np.array([0.0, 0.0, 0.01]))
    img = np.zeros((4, 4), np.uint8)
    for k in range(6):
        w.submit(img, k, Rz, GyroRotation(Rz, 0.001))
    deadline = time.monotonic() + 3.0
    while (not vo.seen or vo.seen[-1][0] != 5) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.stop() and w.dropped >= 4
    assert vo.seen[-1][0] == 5  # the newest frame was processed
    last_R = vo.seen[-1][1]
    assert last_R is not None
    # its prior spans every frame since the last processed one
    steps = 5 - (vo.seen[-2][0] if len(vo.seen) > 1 else -1)
    np.testing.assert_allclose(last_R, so3_exp(np.array([0.0, 0.0, 0.01 * steps])), atol=1e-12)
    last_gyro = vo.gyro[-1]  # so does the local BA's bias-free rotation, and its error adds up
    assert last_gyro is not None
    np.testing.assert_allclose(last_gyro.R_prev_cur, last_R, atol=1e-12)
    assert last_gyro.sigma_rad == pytest.approx(0.001 * steps)
    assert [o.result.t_ns for o in w.poll()] == [t for t, _ in vo.seen]


def test_parameters_carry_descriptions_and_ranges(context: Context) -> None:
    node = VioNode(context=context)
    try:
        d = node.describe_parameter("filter.gravity")
        assert "gravitational" in d.description and d.additional_constraints == "> 0"
        # 0 (automatic) or a VO unit up to 1e6 VO units per metre
        assert node.describe_parameter("init.initial_scale").additional_constraints == \
            ">= 0, bounded above"
        assert "bounded above" in node.describe_parameter(
            "filter.nis_gate_probability").additional_constraints
        assert node.describe_parameter("vo.max_features").description
    finally:
        node.destroy_node()


def test_odometry_rate_can_be_limited(context: Context, sim_drive: FusionInputs) -> None:
    rig = Rig(context, sim_drive, [Parameter("odometry_rate_hz", value=50.0),
                                   Parameter("filter.estimate_time_offset", value=False)])
    try:
        rig.play(sim_drive, until_s=15.0)
        assert rig.node.pipeline.phase is Phase.RUNNING
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                           for m in rig.odom])
        steps = np.diff(stamps)
        assert len(stamps) > 100 and np.median(steps) == 20_000_000
        # the clock offset turned off by its parameter: the diagnostics say so
        values = {kv.key: kv.value for kv in rig.node.diagnostic_status().values}
        assert values["time_offset_estimate_s"] == "off"
    finally:
        rig.close()


@pytest.mark.parametrize("publish_tf", [True, False])
def test_tf_carries_odom_to_base_link(context: Context, sim_drive: FusionInputs,
                                      publish_tf: bool) -> None:
    """Every odometry message has its transform on /tf (tf2_msgs generated by `make install`)."""
    from tf2_msgs.msg import TFMessage  # an ImportError fails: make install generates it

    from vio_ros.ros.tf import TF_QOS

    rig = Rig(context, sim_drive, [Parameter("publish_tf", value=publish_tf),
                                   Parameter("frame_id", value="odom_vio"),
                                   Parameter("odometry_rate_hz", value=50.0)])
    tfs: list[TFMessage] = []
    rig.helper.create_subscription(TFMessage, "/tf", tfs.append, TF_QOS)
    try:
        assert rig.node.tf_backend == ("tf2_msgs" if publish_tf else "off")
        rig.play(sim_drive, until_s=12.0)
        assert rig.node.pipeline.phase is Phase.RUNNING
        n_odom = len(rig.odom)
        assert n_odom > 300
        if not publish_tf:
            rig.wait(lambda: len(tfs) > 0, 0.5)
            assert tfs == [] and rig.node.counters.tf == 0
            return
        assert rig.wait(lambda: len(tfs) >= n_odom, 3.0), (len(tfs), n_odom)
        assert rig.node.counters.tf == rig.node.counters.odometry
        by_stamp = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in rig.odom}
        for tf_msg in tfs:
            assert len(tf_msg.transforms) == 1
            tf = tf_msg.transforms[0]
            assert tf.header.frame_id == "odom_vio" and tf.child_frame_id == "base_link"
            odom = by_stamp[(tf.header.stamp.sec, tf.header.stamp.nanosec)]
            p, t = odom.pose.pose.position, tf.transform.translation
            o, r = odom.pose.pose.orientation, tf.transform.rotation
            assert (t.x, t.y, t.z) == (p.x, p.y, p.z)
            assert (r.w, r.x, r.y, r.z) == (o.w, o.x, o.y, o.z)
        # the body moved: the transforms are not a constant identity
        last = tfs[-1].transforms[0].transform.translation
        assert np.hypot(last.x, last.y) > 5.0
        values = {kv.key: kv.value for kv in rig.fresh_diagnostics().status[0].values}
        assert values["tf"].startswith("tf2_msgs (")
    finally:
        rig.close()


def test_without_tf2_msgs_the_node_says_so_and_runs(context: Context, sim_drive: FusionInputs,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    from vio_ros.ros import tf as tf_module

    monkeypatch.setitem(sys.modules, "tf2_ros", None)  # makes the import raise ImportError
    monkeypatch.setitem(sys.modules, "tf2_msgs.msg", None)
    send, reason = tf_module.make_tf_sender(Node("tf_probe", context=context))
    assert send is None and "make install" in reason
    rig = Rig(context, sim_drive)
    try:
        assert rig.node.tf_backend == "unavailable" and rig.node._send_tf is None
        rig.play(sim_drive, until_s=12.0)
        assert len(rig.odom) > 300 and rig.node.counters.tf == 0
    finally:
        rig.close()


@pytest.mark.parametrize("drive", ["sim_drive", "moving_drive"])
def test_odometry_from_the_first_imu_message_to_the_last(
        context: Context, drive: str, request: pytest.FixtureRequest) -> None:
    """
    External VO from the first image: odometry with no gap over 0.5 s, hand-over included.

    ``sim_drive`` starts with a standstill the VO also sees (the hold goes on while the VO window
    fills), ``moving_drive`` moving at 4 m/s^2 (dead reckoning from v = 0, sigma 10 m/s).
    """
    inputs: FusionInputs = request.getfixturevalue(drive)
    rig = Rig(context, inputs)
    try:
        rig.play(inputs, until_s=15.0)
        node = rig.node
        assert node.pipeline.phase is Phase.RUNNING
        t0 = int(inputs.imu.t_ns[0])
        t_end = node._last_imu_ns  # the last IMU message sent
        assert t_end is not None
        assert rig.wait(lambda: stamp_to_ns(rig.odom[-1].header.stamp) == t_end), (
            stamp_to_ns(rig.odom[-1].header.stamp) - t_end, rig.node.counters)
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                           for m in rig.odom])
        assert (stamps[0] - t0) * 1e-9 <= 0.51
        assert np.max(np.diff(stamps)) * 1e-9 <= 0.5 and np.all(np.diff(stamps) > 0)
        assert node.pipeline.init_ns is not None
        before = [m for m, t in zip(rig.odom, stamps) if t < node.pipeline.init_ns]
        assert len(before) > 50  # odometry before the VO-IMU alignment
        var_v = np.array([np.trace(np.array(m.twist.covariance).reshape(6, 6)[0:3, 0:3])
                          for m in before])
        if drive == "moving_drive":
            assert node.pipeline.motion_ns == t0
            assert np.sqrt(var_v[0]) > 10.0  # the speed is unknown, and says so
        else:
            assert np.sqrt(var_v[-1]) < 0.2  # held at standstill
    finally:
        rig.close()
