"""
Before the filter proper: the standstill, its attitude, the zero-velocity hold, dead reckoning.

:class:`FusionPipeline` hands every IMU sample to a :class:`Standstill` until the VO-IMU
alignment starts the filter. It

1. detects a standstill over the first ``init.static_window_s`` (gravity direction, gyro bias);
2. carries that attitude forward with the gyro, so the alignment can take gravity in V from it
   at the first window pose;
3. holds the filter with zero-velocity updates while the IMU stays still (``standstill_updates``),
   then dead-reckons on the IMU once it moves; without a standstill (moving from the first
   samples) it starts dead reckoning from the mean accelerometer (``moving_start_speed_sigma``);
4. drops the standstill if the VO saw the camera rotate during it (a constant-rate turn looks
   still to an IMU; its "gyro bias" would be the turn rate).

It never owns the filter (a restart replaces it): the pipeline passes the current one in.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from vio_ros.core.eskf import NS, Eskf, ImuSample
from vio_ros.core.geometry import Array, quat_to_rot, rot_between, rot_to_quat, so3_exp, so3_log
from vio_ros.core.initialization import StaticInit, detect_static
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import PipelineOptions
from vio_ros.core.records import FusionRecord, bound_records
from vio_ros.core.state import TH, NominalState


class Standstill:
    """The IMU-only phase before the filter proper (see the module docstring)."""

    def __init__(self, options: PipelineOptions, q_IC: Array, p_IC: Array,
                 count: Callable[[str], None], keep_records: int | None) -> None:
        """
        Set up, with nothing seen yet.

        ``q_IC``/``p_IC``: camera in the IMU frame; ``count(reason)``: the pipeline's counter;
        ``keep_records``: bound on :attr:`records` (None: all).
        """
        self.options = options
        self.q_IC, self.p_IC = q_IC, p_IC
        self._count = count
        self._keep = keep_records
        self.static: StaticInit | None = None
        self.checked = False  # the standstill test had its window
        self.records: list[FusionRecord] = []  # zero-velocity phase before the VO
        self.motion_ns: int | None = None  # when the IMU first showed motion (after a standstill,
        # or its first sample when there was none)
        self.holding = False  # zero-velocity updates (the pipeline adds: not running)
        self.dead_reckoning = False  # after the standstill, IMU only until the filter starts
        self._hold_over = False
        self._next_zupt_ns = 0
        self._static_vo: list[PoseMeasurement] = []  # VO poses inside the standstill window
        self._static_vo_checked = False
        self._R_att: Array | None = None  # R_WI gyro-propagated from the standstill
        self._att_prev: ImuSample | None = None
        self._att_hist: deque[tuple[int, Array]] = deque()  # recent (t_ns, R_WI)
        self.att_at: dict[int, Array] = {}  # R_WI at each windowed VO pose stamp

    def add_imu(self, sample: ImuSample, imu: deque[ImuSample], f: Eskf) -> None:
        """Take one IMU sample (already in ``imu``, the pipeline's buffer) with the filter ``f``."""
        self._check_static(imu)
        self._propagate_attitude(sample)
        self._hold_or_reckon(sample, imu, f)

    def remember_attitude(self, t_ns: int) -> None:
        """Keep the attitude at a windowed VO pose's stamp (it may come late)."""
        if self._R_att is not None:
            earlier = [R for t, R in self._att_hist if t <= t_ns]
            self.att_at[t_ns] = (earlier[-1] if earlier else self._R_att).copy()

    def forget_attitudes_before(self, t_ns: int) -> None:
        """Drop the attitudes kept for poses older than ``t_ns`` (the window slid)."""
        for t in [t for t in self.att_at if t < t_ns]:
            del self.att_at[t]

    def keep_records_before(self, t_ns: int) -> None:
        """Drop the hold's records from ``t_ns`` on (the filter proper covers them now)."""
        self.records = [r for r in self.records if r.t_ns < t_ns]

    # ------------------------------------------------------------------ internals
    def _check_static(self, imu: deque[ImuSample]) -> None:
        if self.checked or not imu:
            return
        span = imu[-1].t_ns - imu[0].t_ns
        if span >= int(self.options.init.static_window_s * 1e9):
            self.static = detect_static(list(imu), self.options.init,
                                        self.options.filter.gravity)
            self.checked = True

    def _propagate_attitude(self, sample: ImuSample) -> None:
        """Carry the standstill attitude forward with the gyro."""
        if self.static is None:
            return
        if self._R_att is None:
            self._R_att = rot_between(self.static.accel_mean, np.array([0.0, 0.0, 1.0]))
            self._att_prev = sample
            return
        prev = self._att_prev
        assert prev is not None
        dt = (sample.t_ns - prev.t_ns) * NS
        self._R_att = self._R_att @ so3_exp((0.5 * (sample.w + prev.w)
                                             - self.static.gyro_bias) * dt)
        self._att_prev = sample
        self._att_hist.append((sample.t_ns, self._R_att))
        while self._att_hist and sample.t_ns - self._att_hist[0][0] > 2_000_000_000:
            self._att_hist.popleft()

    def _hold_or_reckon(self, sample: ImuSample, imu: deque[ImuSample], f: Eskf) -> None:
        """
        Odometry from the IMU, at standstill or moving.

        After a detected standstill the filter holds it with zero-velocity updates while the IMU
        stays still (whether or not the VO has started), then dead-reckons on the IMU once it
        moves. Without a standstill (moving from the first samples, or a "standstill" the VO
        showed to be a constant-rate turn) it dead-reckons from :meth:`_start_moving`. Either
        way the VO-IMU alignment starts the filter proper as usual.
        """
        init = self.options.init
        if self.dead_reckoning:
            f.propagate(sample)
            return
        if not init.standstill_updates:
            self.holding = False
            return
        moving_start = init.moving_start_speed_sigma > 0.0
        if not self.holding:
            if self._hold_over or not self.checked:
                return
            if self.static is None:
                if moving_start:
                    self._start_moving(sample, imu, f)
                return
            if self._R_att is None:
                return
            x = NominalState()
            x.q_WI = rot_to_quat(self._R_att)
            x.b_g = self.static.gyro_bias.copy()
            x.q_IC, x.p_IC = self.q_IC.copy(), self.p_IC.copy()
            if init.initial_scale > 0.0:
                x.s = math.log(init.initial_scale)
            f.initialize(sample, x, f.default_sigmas(1.0, init.zupt_sigma))
            self.holding = True
            self._next_zupt_ns = sample.t_ns
            return
        if self.static is None:  # the VO saw the "standstill" turn: it was a steady cruise
            self.holding = False
            if moving_start:
                self._start_moving(sample, imu, f)
            else:
                self._hold_over = True
            return
        f.propagate(sample)
        if sample.t_ns < self._next_zupt_ns:
            return
        self._next_zupt_ns = sample.t_ns + int(init.zupt_interval_s * 1e9)
        horizon = sample.t_ns - int(init.static_window_s * 1e9)
        recent = [s for s in imu if s.t_ns >= horizon]
        if detect_static(recent, init, self.options.filter.gravity) is None:
            # moving: IMU only (growing covariance) until the VO-IMU alignment starts the filter
            self.holding, self._hold_over, self.dead_reckoning = False, True, True
            self.motion_ns = sample.t_ns
            return
        f.update_zero_velocity(init.zupt_sigma)
        x, sigma = f.x, f.sigma()
        self.records.append(FusionRecord(
            sample.t_ns, x.p_WI.copy(), x.q_WI.copy(), x.v_WI.copy(), x.b_a.copy(),
            x.b_g.copy(), sigma, math.nan, math.nan, math.nan, True, False))
        bound_records(self.records, self._keep)

    def _start_moving(self, sample: ImuSample, imu: deque[ImuSample], f: Eskf) -> None:
        """
        No standstill at the start: dead-reckon on the IMU until the alignment starts the filter.

        Roll and pitch come from the mean accelerometer over the IMU buffer (static_window_s and
        more), with a std that covers the unmodelled acceleration; the velocity is unknown (zero
        with ``moving_start_speed_sigma``), the gyro bias zero with its configured std. The
        heading defines the odometry frame. The covariance then grows as the IMU says.
        """
        init, g = self.options.init, self.options.filter.gravity
        a = np.array([s.a for s in imu])
        a_mean = a.mean(axis=0)
        # what the mean cannot tell from gravity: a horizontal acceleration a_h adds to the norm
        # only as |a|^2 = g^2 + a_h^2; plus the norm's departure from g and the spread around it
        norm = float(np.linalg.norm(a_mean))
        unknown = (math.sqrt(max(norm**2 - g**2, 0.0)) + abs(norm - g)
                   + float(np.linalg.norm(a.std(axis=0))))
        tilt_sigma = max(init.moving_start_tilt_sigma, math.atan2(unknown, g))
        x = NominalState()
        x.q_WI = rot_to_quat(rot_between(a_mean, np.array([0.0, 0.0, 1.0])))
        x.q_IC, x.p_IC = self.q_IC.copy(), self.p_IC.copy()
        if init.initial_scale > 0.0:
            x.s = math.log(init.initial_scale)
        sig = f.default_sigmas(1.0, init.moving_start_speed_sigma)
        sig[TH.start:TH.start + 2] = tilt_sigma  # roll, pitch
        f.initialize(sample, x, sig)
        self._hold_over, self.dead_reckoning = True, True
        self.motion_ns = imu[0].t_ns  # moving since the first sample

    def check_against_vo(self, pose: PoseMeasurement) -> None:
        """
        Drop a standstill during which the VO saw the camera rotate.

        An IMU cannot tell standstill from constant velocity: a vehicle cruising at a constant
        turn rate looks still, and the "gyro bias" would be its turn rate. The VO's rotation over
        the standstill window (no scale needed) tells them apart.
        """
        if self._static_vo_checked:
            return
        st_ = self.static
        if st_ is None or pose.t_ns < st_.t_ns:
            if self.checked and st_ is None:
                self._static_vo_checked = True  # no standstill to check
                return
            window = int(self.options.init.static_window_s * 1e9)
            self._static_vo = [p for p in self._static_vo if pose.t_ns - p.t_ns <= window]
            self._static_vo.append(pose)  # before the standstill test has its window
            return
        self._static_vo_checked = True
        t1 = st_.t_ns
        t0 = t1 - int(self.options.init.static_window_s * 1e9)
        seen = [p for p in self._static_vo if t0 <= p.t_ns <= t1] + [pose]
        self._static_vo = []
        if len(seen) < 4 or seen[-1].t_ns - seen[0].t_ns < (t1 - t0) // 2:
            return
        # rate = slope of the rotation vectors (in I) against time; significant if it exceeds
        # both the threshold and 5 sigma of its own fit (the VO's orientation noise; the norm of
        # three axes, and a noise estimated from few poses)
        R0, R_IC = quat_to_rot(seen[0].q_VC), quat_to_rot(self.q_IC)
        t = np.array([(p.t_ns - seen[0].t_ns) * NS for p in seen])
        phi = np.array([R_IC @ so3_log(R0.T @ quat_to_rot(p.q_VC)) for p in seen])
        A = np.column_stack([t, np.ones_like(t)])
        coef, *_ = np.linalg.lstsq(A, phi, rcond=None)
        rate_I = coef[0]
        dof = max(len(t) - 2, 1)
        noise = float(np.sqrt(np.sum((phi - A @ coef) ** 2) / (3 * dof)))
        rate_sigma = noise / float(np.sqrt(np.sum((t - t.mean()) ** 2)))
        if float(np.linalg.norm(rate_I)) > max(self.options.init.static_max_vo_rate,
                                               5.0 * rate_sigma):
            self._count("standstill_rotating")  # moving: no standstill gravity or gyro bias
            self.static = None
            self._R_att = None
            self._att_hist.clear()
            self.att_at.clear()
