"""
vio_bag_demo: the whole ROS path on data the project generates itself.

1. Renders a car drive (street world, Málaga left camera 800x600 at 20 Hz) with a synthesised
   Xsens-class IMU (100 Hz) and writes it in the Málaga extract's own file layout;
2. converts it with ``malaga_to_bag`` (mcap; ``--compressed``: the images as
   sensor_msgs/CompressedImage, which the node then takes with ``image_transport: compressed``);
3. starts ``vio_node`` (config/malaga.yaml, topics remapped to the bag's), replays the bag into
   it with ``vio_replay`` in real time, and records odometry, ~/scale, ~/vo_pose, /diagnostics;
4. prints the scale convergence and the ATE against the truth and writes plots
   (scale.png, topview.png) and metrics.json.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from vio_ros.core.evaluation.alignment import ate_rms, umeyama
from vio_ros.core.evaluation.fusion import true_scale
from vio_ros.core.io.errors import DataError
from vio_ros.core.io.formats import CameraConfig, read_imu_yaml
from vio_ros.core.sim.imu_synth import SynthOptions, builtin_drive, synthesize_imu
from vio_ros.core.sim.malaga_writer import write_malaga_extract
from vio_ros.core.trajectory import Trajectory
from vio_ros.tools.args import finite_float, seed_int
from vio_ros.tools.common import cli, jsonable
from vio_ros.tools.datasets import REPO, XSENS_YAML
from vio_ros.tools.vio_simulate import default_camera, frame_renderer, load_photos

CONFIG = REPO / "config" / "malaga.yaml" if (REPO / "config" / "malaga.yaml").is_file() \
    else Path(sys.prefix) / "share" / "vio_ros" / "config" / "malaga.yaml"


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="vio_bag_demo", description=__doc__)
    p.add_argument("--out", default="build/demo/ros")
    p.add_argument("--duration", type=finite_float, default=40.0, help="drive length [s]")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--rate", type=finite_float, default=1.0, help="replay speed factor")
    p.add_argument("--compressed", action="store_true",
                   help="the images as sensor_msgs/CompressedImage (the extract's JPEG files, "
                        "malaga_to_bag --compressed), the node with image_transport compressed")
    return p


def make_extract(out: Path, duration: float, seed: int) -> tuple[Path, Trajectory, CameraConfig]:
    """Render the drive into a Málaga-layout extract; return it, the body truth, the camera."""
    noise = read_imu_yaml(XSENS_YAML)
    body = builtin_drive(duration, 100.0, seed)
    imu, truth = synthesize_imu(body, noise, SynthOptions(
        rate_hz=100.0, seed=seed, initial_accel_bias=0.05, initial_gyro_bias=0.002))
    camera = default_camera(20.0)
    render = frame_renderer(truth, camera, "street", load_photos("auto"))
    root = write_malaga_extract(out, "malaga-demo-extract", truth, imu, image_rate_hz=20.0,
                                stereo=False, image_fn=render)
    return root, truth, camera


class Recorder:
    """Subscribe to the node's outputs and keep them (rclpy imported only here)."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped, Vector3Stamped
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor

        rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node("vio_bag_demo_recorder")
        self.odom: list[tuple[int, np.ndarray]] = []
        self.scale: list[tuple[int, float, float]] = []
        self.vo: list[tuple[int, np.ndarray]] = []
        self.diag: dict[str, str] = {}

        def stamp(h: Any) -> int:
            return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)

        def on_odom(m: Any) -> None:
            p = m.pose.pose.position
            self.odom.append((stamp(m.header), np.array([p.x, p.y, p.z])))

        def on_scale(m: Any) -> None:
            self.scale.append((stamp(m.header), m.vector.x, m.vector.y))

        def on_vo(m: Any) -> None:
            p = m.pose.pose.position
            self.vo.append((stamp(m.header), np.array([p.x, p.y, p.z])))

        def on_diag(m: Any) -> None:
            for st in m.status:
                if st.name.startswith("vio_ros"):
                    self.diag = {kv.key: kv.value for kv in st.values}
                    self.diag["message"] = st.message

        self.node.create_subscription(Odometry, "/odometry", on_odom, 500)
        self.node.create_subscription(Vector3Stamped, "/vio_node/scale", on_scale, 50)
        self.node.create_subscription(PoseWithCovarianceStamped, "/vio_node/vo_pose", on_vo, 50)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)

    def spin_while(self, proc: subprocess.Popen[bytes], extra_s: float) -> None:
        """Spin until ``proc`` exits, then ``extra_s`` more."""
        while proc.poll() is None:
            self.ex.spin_once(timeout_sec=0.01)
        end = time.monotonic() + extra_s
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        """Shut the recorder down."""
        self.ex.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def evaluate(rec: Recorder, truth: Trajectory, camera: CameraConfig) -> dict[str, Any]:
    """Scale convergence and ATE of the recorded outputs against the truth."""
    if len(rec.vo) < 10 or len(rec.odom) < 10:
        raise DataError("vio_node", f"too few outputs (odometry {len(rec.odom)}, VO poses "
                                    f"{len(rec.vo)}): see build/ros_log")
    t_vo = np.array([t for t, _ in rec.vo], dtype=np.int64)
    p_vo = np.array([p for _, p in rec.vo])
    q_vo = np.tile([1.0, 0.0, 0.0, 0.0], (len(t_vo), 1))  # the scale uses positions only
    # the project's one definition: the Sim(3) scale GT -> VO over the poses the node fused
    # (each came with the IMU running)
    lam = true_scale(Trajectory(t_vo, p_vo, q_vo), truth, camera)
    t_od = np.array([t for t, _ in rec.odom], dtype=np.int64)
    p_od = np.array([p for _, p in rec.odom])
    inside = (t_od >= truth.t_ns[0]) & (t_od <= truth.t_ns[-1])
    g_od = truth.interpolate(t_od[inside]).p
    ate = ate_rms(p_od[inside], g_od, umeyama(p_od[inside], g_od, with_scale=False))
    path = float(np.sum(np.linalg.norm(np.diff(g_od, axis=0), axis=1)))
    s = np.array([(t, v, sg) for t, v, sg in rec.scale]) if rec.scale else np.zeros((0, 3))
    err = np.abs(s[:, 1] - lam) / lam if len(s) else np.zeros(0)
    t0 = int(t_vo[0])
    outside = np.nonzero(err >= 0.05)[0]
    t5 = None
    if len(s) and (len(outside) == 0 or outside[-1] < len(s) - 1):
        t5 = float((s[outside[-1] + 1, 0] if len(outside) else s[0, 0]) - t0) * 1e-9
    return {
        "true_scale": lam, "final_scale": float(s[-1, 1]) if len(s) else None,
        "final_scale_error": float(err[-1]) if len(err) else None,
        "t_within_5pct": t5, "ate_se3_m": ate, "path_length_m": path,
        "odometry_messages": len(rec.odom), "vo_poses": len(rec.vo),
        "diagnostics": rec.diag, "scale_series": s.tolist(), "vo_start_ns": t0,
    }


def plots(m: dict[str, Any], rec: Recorder, truth: Trajectory, out: Path) -> None:
    """scale.png (lambda with 3 sigma and the true lambda) and topview.png."""
    from vio_ros.core.evaluation.plots import _plt, _save

    plt = _plt()
    s = np.array(m["scale_series"])
    if len(s):
        fig, ax = plt.subplots(figsize=(8, 4))
        t = (s[:, 0] - m["vo_start_ns"]) * 1e-9
        ax.plot(t, s[:, 1], label="λ (vio_node)")
        ax.fill_between(t, s[:, 1] - 3 * s[:, 2], s[:, 1] + 3 * s[:, 2], alpha=0.3,
                        label="±3σ")
        ax.axhline(m["true_scale"], color="k", ls="--", label="true λ")
        ax.set_xlabel("time since the first VO pose [s]")
        ax.set_ylabel("λ [VO units / m]")
        ax.legend()
        _save(fig, out / "scale.png")
    p = np.array([q for _, q in rec.odom])
    t = np.array([t for t, _ in rec.odom], dtype=np.int64)
    inside = (t >= truth.t_ns[0]) & (t <= truth.t_ns[-1])
    g = truth.interpolate(t[inside]).p
    al = umeyama(p[inside], g, with_scale=False)
    fused = al.apply(p[inside])
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(g[:, 0], g[:, 1], "k--", label="truth")
    ax.plot(fused[:, 0], fused[:, 1], label="vio_node odometry (SE(3)-aligned)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    _save(fig, out / "topview.png")


@cli
def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    if not (args.duration >= 10.0 and args.rate > 0):
        raise DataError("--duration/--rate", "duration must be >= 10 s and rate > 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    print(f"vio_bag_demo: rendering a {args.duration:.0f} s drive into a Málaga extract ...")
    extract, truth, camera = make_extract(out, args.duration, args.seed)
    bag = out / "demo_bag"
    if bag.exists():
        import shutil

        shutil.rmtree(bag)
    subprocess.run([sys.executable, "-m", "vio_ros.tools.malaga_to_bag", str(extract), "-o",
                    str(bag), "--imu-config", str(XSENS_YAML)]
                   + (["--compressed"] if args.compressed else []), check=True, env=env)
    image_topic = "/camera/image_raw/compressed" if args.compressed else "/camera/image_raw"
    image_args = ["-p", "image_transport:=compressed", "-r", f"image/compressed:={image_topic}"] \
        if args.compressed else ["-r", f"image:={image_topic}"]
    node = subprocess.Popen(
        [sys.executable, "-m", "vio_ros.ros.vio_node", "--ros-args", "--params-file",
         str(CONFIG), *image_args, "-r", "imu:=/imu/data", "-r",
         "camera_info:=/camera/camera_info"], env=env)
    rec = Recorder()
    try:
        replay = subprocess.Popen(
            [sys.executable, "-m", "vio_ros.ros.replay", str(bag), "--rate", str(args.rate),
             "--topics", "/imu/data", image_topic, "/camera/camera_info",
             "--wait-for-subscribers"], env=env)
        print(f"vio_bag_demo: replaying {bag} into vio_node (real time x{args.rate}) ...")
        rec.spin_while(replay, 2.0)
        if replay.returncode != 0:
            raise DataError("vio_replay", f"exited with {replay.returncode}")
    finally:
        node.send_signal(signal.SIGINT)
        try:
            node.wait(timeout=10)
        except subprocess.TimeoutExpired:
            node.kill()
        rec.close()
    m = evaluate(rec, truth, camera)
    plots(m, rec, truth, out)
    (out / "metrics.json").write_text(json.dumps(jsonable(
        {k: v for k, v in m.items() if k != "scale_series"}), indent=2) + "\n")
    s = np.array(m["scale_series"])
    print(f"vio_bag_demo: true lambda {m['true_scale']:.4f} (Sim(3) of the VO to the truth)")
    for tt in range(0, int(args.duration) + 1, 5):
        if not len(s):
            break
        k = int(np.searchsorted(s[:, 0], m["vo_start_ns"] + tt * 1_000_000_000))
        if k < len(s):
            print(f"  t = {tt:3d} s  lambda = {s[k, 1]:.4f} ± {3 * s[k, 2]:.4f} (3σ)  error "
                  f"{100 * abs(s[k, 1] / m['true_scale'] - 1):.2f} %")
    d = m["diagnostics"]
    err = m["final_scale_error"]
    t5 = m["t_within_5pct"]
    print(f"  final error {'n/a' if err is None else f'{100 * err:.2f} %'}, within 5 % after "
          f"{'never' if t5 is None else f'{t5:.1f} s'}, "
          f"ATE {m['ate_se3_m']:.3f} m over {m['path_length_m']:.0f} m; node: "
          f"{d.get('message', '?')}, dropped frames {d.get('dropped_frames', '?')}, "
          f"latency p95 {d.get('image_to_odometry_latency_ms_p95', '?')} ms -> {out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
