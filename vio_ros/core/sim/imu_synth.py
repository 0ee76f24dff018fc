"""
IMU synthesis from a body trajectory, simulated VO, and the built-in drive.

Body axes: x forward, y left, z up; world W z up, gravity ``[0, 0, -g]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from vio_ros.core.geometry import Array, quat_multiply, quat_to_rot, quats_to_rots, rot_to_quat
from vio_ros.core.io.formats import ImuData
from vio_ros.core.options import ImuNoise
from vio_ros.core.trajectory import Trajectory

# KITTI camera 0 (x right, y down, z forward) -> body (x forward, y left, z up)
R_CB_KITTI = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # v_C = R_CB v_B


@dataclass
class SynthOptions:
    """IMU synthesis options."""

    rate_hz: float = 100.0  # output rate [Hz]
    gravity: float = 9.81  # [m/s^2]
    seed: int = 0  # random seed for noise and biases
    initial_accel_bias: float = 0.0  # std of the initial accelerometer bias [m/s^2]
    initial_gyro_bias: float = 0.0  # std of the initial gyro bias [rad/s]
    noise_free: bool = False  # True: exact specific force and rate, no noise, no bias


def _wxyz_to_scipy(q: Array) -> Rotation:
    return Rotation.from_quat(np.column_stack([q[:, 1:4], q[:, 0]]))


def _scipy_to_wxyz(r: Rotation) -> Array:
    xyzw = r.as_quat()
    q = np.column_stack([xyzw[:, 3], xyzw[:, 0:3]])
    return q * np.where(q[:, :1] < 0.0, -1.0, 1.0)


def synthesize_imu(body: Trajectory, noise: ImuNoise, options: SynthOptions,
                   ) -> tuple[ImuData, Trajectory]:
    """
    IMU samples along the body trajectory T_WI, and the body truth at the IMU stamps.

    Positions are interpolated with a C2 cubic spline, rotations with scipy's RotationSpline;
    specific force ``R_WI^T (p'' - g_W)``, rate from the spline (body frame). Noise densities and
    bias random walks from ``noise`` (discrete std = density * sqrt(rate)).
    """
    if len(body) < 4:
        raise ValueError("need at least 4 poses to synthesise an IMU")
    t = (body.t_ns - body.t_ns[0]).astype(np.float64) * 1e-9
    dt = 1.0 / options.rate_hz
    n = int(np.floor(t[-1] / dt)) + 1
    ts = np.arange(n) * dt
    t_ns = body.t_ns[0] + np.round(ts * 1e9).astype(np.int64)
    pos = CubicSpline(t, body.p, axis=0)
    rot = RotationSpline(t, _wxyz_to_scipy(body.q))
    acc_W = pos(ts, 2)
    R = rot(ts)
    g_W = np.array([0.0, 0.0, -options.gravity])
    f_I = R.inv().apply(acc_W - g_W)
    w_I = rot(ts, 1)
    truth = Trajectory(t_ns, pos(ts), _scipy_to_wxyz(R))
    if options.noise_free:
        return ImuData(t_ns, w_I, f_I), truth
    rng = np.random.default_rng(options.seed)
    sa = noise.accel_noise_density / np.sqrt(dt)
    sg = noise.gyro_noise_density / np.sqrt(dt)
    ba = rng.normal(0.0, options.initial_accel_bias, 3) + np.cumsum(
        rng.normal(0.0, noise.accel_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    bg = rng.normal(0.0, options.initial_gyro_bias, 3) + np.cumsum(
        rng.normal(0.0, noise.gyro_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    a = f_I + ba + rng.normal(0.0, sa, (n, 3))
    w = w_I + bg + rng.normal(0.0, sg, (n, 3))
    return ImuData(t_ns, w, a), truth


def forward_camera_T_BS(p_BC: Array | None = None) -> Array:
    """T_BS (4x4) of a forward-looking optical camera (z along body x) at ``p_BC`` [m]."""
    T = np.eye(4)
    T[:3, :3] = R_CB_KITTI.T
    if p_BC is not None:
        T[:3, 3] = p_BC
    return T


def kitti_to_body(cam: Trajectory, p_BC: Array) -> tuple[Trajectory, Array]:
    """
    Camera-0 poses (KITTI world = first camera frame, y down) -> body poses T_WI in a z-up.

    W (W = the first body frame), and T_BS (4x4) of the camera in the body.
    """
    R_BC = R_CB_KITTI.T
    R_WK = R_BC  # so that the first body frame is W
    R_KC = quats_to_rots(cam.q)
    R_WB = np.einsum("ij,njk,kl->nil", R_WK, R_KC, R_CB_KITTI)
    p_WC = cam.p @ R_WK.T
    p_WB = p_WC - np.einsum("nij,j->ni", R_WB, p_BC)
    T_BS = np.eye(4)
    T_BS[:3, :3] = R_BC
    T_BS[:3, 3] = p_BC
    q = np.array([rot_to_quat(Rm) for Rm in R_WB]).reshape(-1, 4)
    return Trajectory(cam.t_ns, p_WB, q), T_BS


def builtin_drive(duration_s: float = 60.0, rate_hz: float = 200.0, seed: int = 0,
                  standstill_s: float = 2.0, mean_speed_mps: float = 7.0) -> Trajectory:
    """
    Simulate a car-like drive (body poses T_WI).

    A standstill of ``standstill_s`` [s], then speed changes around ``mean_speed_mps`` [m/s]
    (+-43 % and +-29 % sines) and turns with small pitch/roll from the road, sampled at
    ``rate_hz`` [Hz].
    """
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0.0, 2.0 * np.pi, 6)
    dt = 1.0 / rate_hz
    ts = np.arange(int(duration_s * rate_hz) + 1) * dt
    u = np.clip((ts - standstill_s) / 3.0, 0.0, 1.0)
    ramp = u * u * (3.0 - 2.0 * u)  # smooth start after the standstill
    speed = ramp * mean_speed_mps / 7.0 * (7.0 + 3.0 * np.sin(0.21 * ts + ph[0])
                                           + 2.0 * np.sin(0.57 * ts + ph[1]))
    yaw_rate = ramp * (0.12 * np.sin(0.11 * ts + ph[2]) + 0.10 * np.sin(0.31 * ts + ph[3]))
    yaw = np.cumsum(yaw_rate) * dt
    pitch = ramp * 0.02 * np.sin(0.4 * ts + ph[4])
    roll = ramp * 0.015 * np.sin(0.7 * ts + ph[5]) + 0.03 * yaw_rate * speed / 9.81
    vx = speed * np.cos(yaw) * np.cos(pitch)
    vy = speed * np.sin(yaw) * np.cos(pitch)
    vz = -speed * np.sin(pitch)
    p = np.column_stack([np.cumsum(vx), np.cumsum(vy), np.cumsum(vz)]) * dt
    p -= p[0]
    R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    t_ns = np.round(ts * 1e9).astype(np.int64) + 1_000_000_000_000
    return Trajectory(t_ns, p, _scipy_to_wxyz(R))


def shuttle_drive(duration_s: float = 60.0, rate_hz: float = 200.0, lap_s: float = 60.0,
                  distance_m: float = 120.0, standstill_s: float = 4.0) -> Trajectory:
    """
    Simulate a haul truck's shuttle (body poses T_WI): out, stop, back in reverse, stop; repeated.

    Each lap of ``lap_s`` [s] is a standstill of ``standstill_s`` [s], ``distance_m`` [m] forward
    (speed ``2 D / T`` at most, zero speed and acceleration at both ends), a standstill, and the
    same way back in reverse. The lateral weave (1 m over 60 m), pitch and roll depend on the
    position along the road only, so the motion is periodic: the camera is at the same pose at
    the same time of every lap (one lap of images serves any number of laps).
    """
    leg = 0.5 * lap_s - standstill_s
    if not (leg > 0.0 and distance_m > 0.0):
        raise ValueError("shuttle_drive: need lap_s > 2 * standstill_s and distance_m > 0")
    dt = 1.0 / rate_hz
    ts = np.arange(round(duration_s * rate_hz) + 1) * dt
    tau = np.mod(ts, lap_s)
    u_out = np.clip((tau - standstill_s) / leg, 0.0, 1.0)
    u_back = np.clip((tau - 2.0 * standstill_s - leg) / leg, 0.0, 1.0)

    def h(u: Array) -> Array:  # 0 -> 1 with zero first and second derivatives at both ends
        return u - np.sin(2.0 * np.pi * u) / (2.0 * np.pi)

    x = distance_m * (h(u_out) - h(u_back))
    k = 2.0 * np.pi / 60.0
    y = 1.0 * np.sin(k * x)
    yaw = np.arctan(1.0 * k * np.cos(k * x))  # the heading follows the road, also in reverse
    pitch = 0.01 * np.sin(2.0 * np.pi * x / 37.0)
    roll = 0.01 * np.sin(2.0 * np.pi * x / 23.0)
    p = np.column_stack([x, y, np.zeros_like(x)])  # a flat road; pitch and roll from the body
    R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    t_ns = np.round(ts * 1e9).astype(np.int64) + 1_000_000_000_000
    return Trajectory(t_ns, p, _scipy_to_wxyz(R))


def shuttle_road(lap_s: float = 60.0, distance_m: float = 120.0, standstill_s: float = 4.0,
                 beyond_m: float = 80.0, rate_hz: float = 50.0) -> Trajectory:
    """
    Return the road of :func:`shuttle_drive`, driven once (to build the street world around).

    The out leg of a shuttle ``beyond_m`` [m] longer on the same road, so the street also runs
    on past the far stop, where the camera looks.
    """
    longer = shuttle_drive(lap_s, rate_hz, lap_s, distance_m + beyond_m, standstill_s)
    t = (longer.t_ns - longer.t_ns[0]) * 1e-9
    leg = (t >= standstill_s) & (t <= 0.5 * lap_s)
    return Trajectory(longer.t_ns[leg], longer.p[leg], longer.q[leg])


def rotation_dance(duration_s: float = 30.0, rate_hz: float = 200.0, seed: int = 0,
                   standstill_s: float = 1.0) -> Trajectory:
    """
    Simulate a calibration motion (body poses T_WI): turns about all three axes, little travel.

    As one moves a sensor rig for a camera-IMU calibration: yaw, pitch and roll swing by up to
    ~0.35 rad at 0.2-0.7 Hz (rates up to ~1 rad/s) while the body drifts by a few decimetres, so
    the images are dominated by rotation. A standstill of ``standstill_s`` [s] first.
    """
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0.0, 2.0 * np.pi, 9)
    dt = 1.0 / rate_hz
    ts = np.arange(int(duration_s * rate_hz) + 1) * dt
    u = np.clip((ts - standstill_s) / 1.0, 0.0, 1.0)
    ramp = u * u * (3.0 - 2.0 * u)
    yaw = ramp * (0.35 * np.sin(2 * np.pi * 0.23 * ts + ph[0]) - 0.35 * np.sin(ph[0]))
    pitch = ramp * (0.25 * np.sin(2 * np.pi * 0.41 * ts + ph[1]) - 0.25 * np.sin(ph[1]))
    roll = ramp * (0.25 * np.sin(2 * np.pi * 0.67 * ts + ph[2]) - 0.25 * np.sin(ph[2]))
    p = np.column_stack([ramp * 0.3 * np.sin(2 * np.pi * 0.11 * ts + ph[k]) for k in (3, 4, 5)])
    p -= p[0]
    R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    t_ns = np.round(ts * 1e9).astype(np.int64) + 1_000_000_000_000
    return Trajectory(t_ns, p, _scipy_to_wxyz(R))


@dataclass
class VoSimOptions:
    """Simulated VO black box."""

    rate_hz: float = 10.0  # VO output rate [Hz]
    scale: float = 1.0  # VO units per metre
    sigma_p: float = 0.02  # white position noise [m] (before scaling)
    sigma_theta: float = 0.003  # white orientation noise [rad]
    seed: int = 1


def simulate_vo(body: Trajectory, T_BS: Array, options: VoSimOptions) -> Trajectory:
    """Camera poses T_VC in an arbitrary VO frame, positions in VO units, with noise."""
    rng = np.random.default_rng(options.seed)
    step = 1e9 / options.rate_hz
    t_ns = np.arange(body.t_ns[0], body.t_ns[-1], step).astype(np.int64)
    b = body.interpolate(t_ns)
    R_WI = quats_to_rots(b.q)
    R_IC = T_BS[:3, :3]
    p_WC = b.p + R_WI @ T_BS[:3, 3]
    R_VW = Rotation.from_rotvec(rng.normal(0.0, 1.0, 3)).as_matrix()
    p_VW = rng.normal(0.0, 5.0, 3)
    q_VW = rot_to_quat(R_VW)
    q_IC = rot_to_quat(R_IC)
    p = options.scale * (p_WC @ R_VW.T + p_VW + rng.normal(0.0, options.sigma_p, p_WC.shape))
    q = np.empty((len(t_ns), 4))
    for i in range(len(t_ns)):
        dq = Rotation.from_rotvec(rng.normal(0.0, options.sigma_theta, 3)).as_matrix()
        q_WC = quat_multiply(b.q[i], q_IC)
        q[i] = rot_to_quat(dq @ quat_to_rot(quat_multiply(q_VW, q_WC)))
    return Trajectory(t_ns, p, q)
