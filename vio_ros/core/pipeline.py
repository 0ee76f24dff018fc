"""
Time-ordered fusion of IMU samples and VO poses: initialisation, filter, records.

The node and the offline tools share this class. Feed IMU samples with :meth:`add_imu` and VO poses
with :meth:`add_vo` (a pose may arrive after newer IMU samples: it is applied at its stamp). The
pipeline detects standstill, initialises lambda (configured or by VO-IMU alignment), anchors the
vision frame, runs the ESKF and re-anchors when the VO starts a new map or keeps being rejected.
The phase before the filter proper (standstill, zero-velocity hold, dead reckoning) is
:class:`vio_ros.core.standstill.Standstill`'s; the alignment as run and lambda0's re-check are
:mod:`vio_ros.core.scale_check`'s (this class carries out the restarts the re-check asks for).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from vio_ros.core import state as st
from vio_ros.core.eskf import IMU_NON_FINITE, NS, Eskf, ImuSample, interpolate_imu
from vio_ros.core.geometry import Array, quat_to_rot, rot_to_quat
from vio_ros.core.initialization import (
    AlignmentResult,
    GyroBiasFit,
    StaticInit,
    fit_gyro_bias,
    world_from_vision,
)
from vio_ros.core.jumps import jump_is_coherent
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import ImuNoise, PipelineOptions
from vio_ros.core.records import FusionRecord as FusionRecord
from vio_ros.core.records import bound_records
from vio_ros.core.scale_check import Aligner, Restart, ScaleCheck, ScaleRecheck
from vio_ros.core.standstill import Standstill
from vio_ros.core.state import TH, NominalState


class Phase(Enum):
    """Pipeline life cycle."""

    WAITING = "waiting"  # no VO pose yet
    ALIGNING = "aligning"  # collecting the alignment window
    RUNNING = "running"  # filter initialised


@dataclass
class PipelineStats:
    """Counters for diagnostics."""

    imu_samples: int = 0
    imu_rejected: int = 0
    # the IMU samples dropped, by reason: "stamp" (not increasing), "non_finite", "out_of_range"
    imu_reasons: dict[str, int] = field(default_factory=dict)
    vo_poses: int = 0
    updates: int = 0
    rejected_updates: int = 0
    reanchors: int = 0
    # runs of gated poses not re-anchored on (each counted once): the last
    # max_consecutive_rejections of them did not follow the filter's predictions through one
    # similarity (jumps.jump_is_coherent), so the VO was taken for faulty, not jumped, and the
    # filter coasted on the IMU
    faulty_vo_runs: int = 0
    nis_sum: float = 0.0
    reasons: dict[str, int] = field(default_factory=dict)
    # the accepted VO updates' innovations split up (position in VO units, rotation in rad):
    # NIS of each 3-dof block, and per axis the sums of r^2, of R's and of S's diagonal
    innovations: int = 0
    nis_position_sum: float = 0.0
    nis_rotation_sum: float = 0.0
    innovation_sq_sum: Array = field(default_factory=lambda: np.zeros(6))
    noise_var_sum: Array = field(default_factory=lambda: np.zeros(6))
    innovation_var_sum: Array = field(default_factory=lambda: np.zeros(6))

    def copy(self) -> PipelineStats:
        """Return a copy whose ``reasons`` is its own (the sums are rebound, never mutated)."""
        return dataclasses.replace(self, reasons=dict(self.reasons),
                                   imu_reasons=dict(self.imu_reasons))

    @property
    def nis_mean(self) -> float | None:
        """Return the accepted VO updates' mean NIS (6 dof), None before the first."""
        return self.nis_sum / self.updates if self.updates else None

    def add_innovation(self, r: Array, S: Array, R: Array) -> None:
        """Add one accepted update's innovation ``r`` (6,), its covariance ``S`` and noise ``R``."""
        self.innovations += 1
        self.nis_position_sum += float(r[:3] @ np.linalg.solve(S[:3, :3], r[:3]))
        self.nis_rotation_sum += float(r[3:] @ np.linalg.solve(S[3:, 3:], r[3:]))
        self.innovation_sq_sum = self.innovation_sq_sum + r**2
        self.noise_var_sum = self.noise_var_sum + np.diag(R)
        self.innovation_var_sum = self.innovation_var_sum + np.diag(S)

    def innovation_summary(self) -> dict[str, Any]:
        """
        Split up the accepted VO updates' innovations: what makes the NIS what it is.

        ``nis_position_mean`` / ``nis_rotation_mean``: the NIS of each 3-dof block (3 each when
        consistent); per axis (VO-frame position [VO units], then rotation [rad]):
        ``innovation_rms`` (the residuals), ``innovation_sqrt_R`` (the measurement noise
        assumed) and ``innovation_sqrt_HPH`` (the filter's own share of S = H P H^T + R), each
        the square root of the mean over the updates (lists of 6). Residuals well below both say
        R is too large; H P H^T above the residuals that the filter holds its own state too
        uncertain. Every value None before the first accepted update.
        """
        n = self.innovations
        if n == 0:
            return dict.fromkeys(("nis_position_mean", "nis_rotation_mean", "innovation_rms",
                                  "innovation_sqrt_R", "innovation_sqrt_HPH"))
        hph = np.maximum(self.innovation_var_sum - self.noise_var_sum, 0.0) / n
        return {"nis_position_mean": self.nis_position_sum / n,
                "nis_rotation_mean": self.nis_rotation_sum / n,
                "innovation_rms": np.sqrt(self.innovation_sq_sum / n).tolist(),
                "innovation_sqrt_R": np.sqrt(self.noise_var_sum / n).tolist(),
                "innovation_sqrt_HPH": np.sqrt(hph).tolist()}


def vo_velocity(poses: list[PoseMeasurement], span_s: float = 1.0) -> Array:
    """Velocity (3,) [VO units/s] in V at the first pose: quadratic fit over ``span_s``."""
    t0 = poses[0].t_ns
    sel = [p for p in poses if (p.t_ns - t0) * NS <= span_s]
    if len(sel) < 3:
        sel = poses[:3]
    t = np.array([(p.t_ns - t0) * NS for p in sel])
    z = np.array([p.p_VC for p in sel])
    A = np.column_stack([np.ones_like(t), t, t * t])
    coef, *_ = np.linalg.lstsq(A, z, rcond=None)
    return np.asarray(coef[1], dtype=np.float64)


class FusionPipeline:
    """IMU + VO pose fusion with metric scale. ``q_IC``/``p_IC``: camera in the IMU frame."""

    def __init__(self, options: PipelineOptions, noise: ImuNoise, *, q_IC: Array,
                 p_IC: Array, keep_records: int | None = None) -> None:
        """
        Set up the pipeline (no filter yet: it starts with the VO).

        ``keep_records``: keep only about the newest this many records (and standstill
        records), for a process that runs for hours; None keeps all (offline evaluation).
        """
        options.validate()
        if keep_records is not None and keep_records < 1:
            raise ValueError("keep_records must be >= 1 or None")
        self.keep_records = keep_records
        self.options = options
        self.noise = noise
        self.q_IC = np.asarray(q_IC, dtype=np.float64)
        self.p_IC = np.asarray(p_IC, dtype=np.float64)
        self.filter = Eskf(options.filter, noise)
        self._td0 = 0.0  # the VO clock offset a (re)started filter starts from [s]
        self.phase = Phase.WAITING
        self.stats = PipelineStats()
        self.records: list[FusionRecord] = []
        self.alignment: AlignmentResult | None = None
        self.first_vo_ns: int | None = None
        self.init_ns: int | None = None  # when the filter became available (causal time)
        self._imu: deque[ImuSample] = deque()
        self._pending: list[PoseMeasurement] = []  # VO poses newer than the newest IMU sample
        self._last_vo_ns: int | None = None  # newest VO pose taken (older ones are out of order)
        self._window: list[PoseMeasurement] = []
        self._last_imu_ns: int | None = None
        self._last_attempt_ns: int | None = None
        self._map_id: int | None = None
        self._map_start_ns = 0
        self._last_jump_ns: int | None = None  # the last re-anchor for persistent rejections
        # the gated poses since the last accepted one: (VO position, its prediction) [VO units]
        # and the position's measurement std, for telling a jump from a faulty VO
        self._gated: deque[tuple[Array, Array, float]] = deque(
            maxlen=options.filter.max_consecutive_rejections)
        self._faulty_run = False  # this run of gated poses is counted in faulty_vo_runs
        self._cam_hist: deque[tuple[int, Array]] = deque()  # (t_ns, p_WC) while running
        # before the filter proper: standstill, its attitude, zero-velocity hold, dead reckoning
        self.still = Standstill(options, self.q_IC, self.p_IC, self._count, keep_records)
        # the VO-IMU alignment (lambda0) and its re-check over the data since the filter start
        self.aligner = Aligner(options, self.q_IC, self.p_IC, self._gyro_bias)
        self.recheck = ScaleRecheck(self.aligner)
        self._replaying_after: int | None = None  # a restart replays: no records up to here
        self.started_at_end = False  # the filter was started by :meth:`finish`
        self.last_imu_problem = ""  # why the last IMU sample add_imu refused was refused
        # no standstill: the gyro bias fitted to the VO's rotations (init.gyro_bias_from_vo),
        # with the window's first stamp and span [s] it was fitted over
        self.gyro_bias_fit: GyroBiasFit | None = None
        self._fit_window: tuple[int, float] | None = None

    # ------------------------------------------------------------------ input
    def add_imu(self, sample: ImuSample) -> bool:
        """
        Add one IMU sample.

        Returns False (and counts it, with the reason in ``stats.imu_reasons`` and the problem
        in :attr:`last_imu_problem`) if its stamp does not increase, or its values are not
        finite or beyond an IMU's range (``FilterOptions.max_gyro_rad_s`` / ``max_accel_m_s2``).
        """
        fo = self.options.filter
        problem: str | None
        if self._last_imu_ns is not None and sample.t_ns <= self._last_imu_ns:
            problem, reason = (f"header.stamp: {sample.t_ns} ns does not increase (last "
                               f"{self._last_imu_ns} ns)"), "stamp"
        else:
            problem = sample.problem(fo.max_gyro_rad_s, fo.max_accel_m_s2)
            reason = "non_finite" if problem == IMU_NON_FINITE else "out_of_range"
        if problem is not None:
            self.stats.imu_rejected += 1
            self.stats.imu_reasons[reason] = self.stats.imu_reasons.get(reason, 0) + 1
            self.last_imu_problem = problem
            return False
        self._last_imu_ns = sample.t_ns
        self.stats.imu_samples += 1
        if self.phase is Phase.RUNNING:
            self.filter.propagate(sample)
            self._remember_camera(sample.t_ns)
            self.recheck.add_imu(sample)
        else:
            self._imu.append(sample)
            self._trim_pre_buffer()
            self.still.add_imu(sample, self._imu, self.filter)  # only before the filter proper
        self._flush_pending()
        return True

    @property
    def static(self) -> StaticInit | None:
        """Return the standstill at the start (gravity, gyro bias), if any."""
        return self.still.static

    @property
    def scale_check(self) -> ScaleCheck | None:
        """Return lambda0's re-check (configured or automatic), once it has run."""
        return self.recheck.scale_check

    @property
    def scale_recheck(self) -> ScaleCheck | None:
        """Return the automatic re-check that followed a configured lambda0's restart."""
        return self.recheck.scale_recheck

    def _gyro_bias(self) -> Array:
        """Return the standstill's gyro bias [rad/s] (3,), else the VO's fit, else zeros."""
        if self.static is not None:
            return self.static.gyro_bias
        if self.gyro_bias_fit is not None:
            return self.gyro_bias_fit.b_g
        return np.zeros(3)

    def _fit_gyro_bias(self) -> None:
        """
        Fit the gyro bias to the VO over the window (no standstill, ``init.gyro_bias_from_vo``).

        From ``init.vo_settle_s`` after the window's first pose (a VO's first frames carry its
        start-up transient: S-PTAM's first second on KITTI 00 took the fit 6 mrad/s off), and
        again only when that stretch slid or grew ``init.gyro_bias_refit_growth`` times since
        the last fit: the alignment's preintegration is kept per bias.
        """
        init = self.options.init
        if self.static is not None or not init.gyro_bias_from_vo:
            return
        poses = self.aligner.settled(self._window)
        if len(poses) < 2:
            return
        first, span_s = poses[0].t_ns, (poses[-1].t_ns - poses[0].t_ns) * NS
        if self._fit_window is not None and self._fit_window[0] == first \
                and span_s < init.gyro_bias_refit_growth * self._fit_window[1]:
            return
        fit = fit_gyro_bias(list(self._imu), poses, q_IC=self.q_IC,
                            keyframe_interval_s=init.align_keyframe_interval_s)
        if fit is not None:
            self.gyro_bias_fit = fit
            self._fit_window = (first, span_s)

    def gyro_bias_estimate(self) -> tuple[Array, float] | None:
        """
        Return the running filter's gyro bias [rad/s] (3,) and its largest axis' sigma [rad/s].

        None before the filter runs.
        """
        if self.phase is not Phase.RUNNING:
            return None
        P = self.filter.P[st.BG, st.BG]
        return self.filter.x.b_g.copy(), float(np.sqrt(np.max(np.diag(P))))

    @property
    def motion_ns(self) -> int | None:
        """Return when the IMU first showed motion (None while still)."""
        return self.still.motion_ns

    @property
    def standstill_records(self) -> list[FusionRecord]:
        """Return the zero-velocity phase's records, before the filter proper."""
        return self.still.records

    @property
    def holding(self) -> bool:
        """Tell whether the filter runs on zero-velocity updates (standstill, before the start)."""
        return self.still.holding and self.phase is not Phase.RUNNING

    @property
    def dead_reckoning(self) -> bool:
        """
        Tell whether the filter runs on the IMU alone.

        That is: moving after a standstill, before the VO-IMU alignment starts the filter. Its
        covariance grows as the IMU noise and biases say.
        """
        return self.still.dead_reckoning and self.phase is not Phase.RUNNING

    def add_vo(self, pose: PoseMeasurement) -> None:
        """Add one VO camera pose (applied once the IMU has reached its stamp)."""
        if not (np.all(np.isfinite(pose.p_VC)) and np.all(np.isfinite(pose.q_VC))):
            self._count("non_finite")
            return
        n = float(np.linalg.norm(pose.q_VC))
        if not 0.9 < n < 1.1:  # not a rotation: a broken source, not rounding
            self._count("bad_quaternion")
            return
        if n != 1.0:
            pose = dataclasses.replace(pose, q_VC=np.asarray(pose.q_VC) / n)
        if self._last_vo_ns is not None and pose.t_ns <= self._last_vo_ns:
            self._count("out_of_order")  # a duplicate or an older pose: dropped, counted
            return
        self._last_vo_ns = pose.t_ns
        self.stats.vo_poses += 1
        self._pending.append(pose)  # in stamp order: an older one was dropped above
        self._flush_pending()

    def finish(self) -> None:
        """
        Tell the pipeline that no more data will come (offline runs: the end of a recording).

        If the filter is still waiting for a confident VO-IMU alignment, the alignment over the
        whole window is accepted as at ``init.align_max_window_s``: when it fits and the VO
        moved, the filter starts from it, with its honest (wide) lambda std, and replays the
        window. Waiting longer cannot make it more precise, and a clip shorter than the longest
        window (a 10 s hand-held clip) would otherwise never get a metric trajectory.
        ``started_at_end`` tells that this happened. Online (the node) the data never end.
        """
        if self.phase is Phase.ALIGNING and self._window:
            self._try_initialize(final=True)
            self.started_at_end = self.phase is Phase.RUNNING

    # ------------------------------------------------------------------ internals
    def _count(self, reason: str) -> None:
        self.stats.reasons[reason] = self.stats.reasons.get(reason, 0) + 1

    def _trim_pre_buffer(self) -> None:
        """Before the first VO pose keep only what the static test and alignment need."""
        if self.phase is Phase.WAITING and self._imu:
            keep = int((self.options.init.static_window_s + 1.0) * 1e9)
            while len(self._imu) > 2 and self._imu[-1].t_ns - self._imu[1].t_ns > keep \
                    and self.still.checked:
                self._imu.popleft()

    def _remember_camera(self, t_ns: int) -> None:
        """Keep the camera position p_WC [m] at IMU rate for the last buffer_duration_s + 5 s."""
        x = self.filter.x
        self._cam_hist.append((t_ns, x.p_WI + quat_to_rot(x.q_WI) @ x.p_IC))
        horizon = t_ns - int((self.options.filter.buffer_duration_s + 5.0) * 1e9)
        while self._cam_hist and self._cam_hist[0][0] < horizon:
            self._cam_hist.popleft()

    def _camera_at(self, t_ns: int) -> Array | None:
        h = self._cam_hist
        if not h or t_ns < h[0][0] or t_ns > h[-1][0]:
            return None
        k = next(i for i in range(len(h) - 1, -1, -1) if h[i][0] <= t_ns)
        if k + 1 >= len(h) or h[k][0] == t_ns:
            return h[k][1]
        (t0, p0), (t1, p1) = h[k], h[k + 1]
        return p0 + (p1 - p0) * ((t_ns - t0) / (t1 - t0))

    def new_map_scale(self, pose: PoseMeasurement) -> float | None:
        """
        Lambda of a new VO map from the metric length of its unit baseline, if measurable.

        The VO sets one unit = the distance its camera moved between the two initial frames
        (``pose.unit_ns``); the filter knows that distance in metres from its own trajectory.
        """
        if pose.unit_ns is None:
            return None
        a, b = (self._camera_at(t) for t in pose.unit_ns)
        if a is None or b is None:
            return None
        d = float(np.linalg.norm(b - a))
        if d < self.options.init.align_min_displacement_m:
            return None
        return 1.0 / d

    def _flush_pending(self) -> None:
        while self._pending and self._last_imu_ns is not None \
                and self._pending[0].t_ns <= self._last_imu_ns:
            pose = self._pending.pop(0)
            self._process_vo(pose)

    def _process_vo(self, pose: PoseMeasurement) -> None:
        if self.phase is Phase.RUNNING:
            self._update(pose, replayed=False)
            return
        self.still.check_against_vo(pose)
        if self.phase is Phase.ALIGNING:
            self._trim_aligning(pose)
        if not self._imu or pose.t_ns < self._imu[0].t_ns:
            self._count("before_imu")
            return
        if self.phase is Phase.WAITING:
            self.first_vo_ns = pose.t_ns
            self.phase = Phase.ALIGNING
            self._map_id = pose.map_id
            self._map_start_ns = pose.t_ns
            self._window = []
        if pose.map_id != self._map_id:  # VO restarted during the window: start again
            self._window = []
            self._map_id = pose.map_id
            self._map_start_ns = pose.t_ns
        settle = self.options.init.vo_settle_s if self.options.init.initial_scale <= 0.0 \
            else self.options.init.vo_settle_fixed_s
        if (pose.t_ns - self._map_start_ns) * NS < settle:
            return  # the VO's start-up transient would bias the automatic lambda0
        self._window.append(pose)
        self.still.remember_attitude(pose.t_ns)  # the attitude at the pose's stamp
        self._try_initialize()

    def _trim_aligning(self, pose: PoseMeasurement) -> None:
        """
        Bound the memory while no alignment succeeds (the window slides; this may last).

        Keeps the IMU samples from ``buffer_duration_s`` + 1 s before the window's first pose
        (or this pose), so that late VO poses still find theirs, and the attitudes of the
        window's poses.
        """
        oldest = self._window[0].t_ns if self._window else pose.t_ns
        horizon = oldest - int((self.options.filter.buffer_duration_s + 1.0) * 1e9)
        while len(self._imu) > 2 and self._imu[1].t_ns < horizon:
            self._imu.popleft()
        self.still.forget_attitudes_before(oldest)

    def _gravity_in_vision(self) -> Array | None:
        """Gravity in V at the first window pose from the standstill attitude, if any."""
        R_WI = self.still.att_at.get(self._window[0].t_ns)
        if self.static is None or R_WI is None:
            return None
        R_VI = quat_to_rot(self._window[0].q_VC) @ quat_to_rot(self.q_IC).T
        g_W = np.array([0.0, 0.0, -self.options.filter.gravity])
        return R_VI @ R_WI.T @ g_W

    def _try_initialize(self, final: bool = False) -> None:
        """
        Start the filter from the alignment over the window once it is ready.

        ``final``: the data have ended; accept the window as at the longest one.
        """
        init = self.options.init
        first, last = self._window[0], self._window[-1]
        span_s = (last.t_ns - first.t_ns) * NS
        longest = 0.0 if final else init.align_max_window_s
        fixed = init.initial_scale if init.initial_scale > 0.0 else None
        min_window = init.align_min_window_s if fixed is None else init.align_min_window_fixed_s
        if span_s < min_window or len(self._window) < 3:
            return
        if self._last_attempt_ns is not None and last.t_ns - self._last_attempt_ns < 250_000_000 \
                and span_s < longest:
            return
        self._last_attempt_ns = last.t_ns
        self._fit_gyro_bias()
        g_V = self._gravity_in_vision()  # from the standstill, if any
        result = self.aligner.align(list(self._imu), self._window, fixed, g_V)
        if result is None:
            if span_s >= longest:  # give up on this window, slide it
                self._window = self._window[len(self._window) // 2:]
            return
        disp_m = float(np.linalg.norm(last.p_VC - first.p_VC)) / result.scale
        fits = result.residual_rms_m < init.align_max_residual
        good = self.aligner.confident(result, self._window) if fixed is None \
            else disp_m >= init.align_min_displacement_m
        if not good and span_s < longest:
            return
        if not good and (disp_m < init.align_min_displacement_m or not fits):
            # no motion, or a window the model cannot explain (a VO transient): slide it
            self._window = self._window[len(self._window) // 2:]
            return
        if fixed is not None:
            # With lambda0 given, the alignment's v0 and b_a absorb the lambda0 error; start
            # from the VO's own velocity in metres instead (v = v_VO / lambda0, exactly the
            # correlation the filter is initialised with) and a zero bias.
            result.v0_V = self._body_velocity_from_vo(fixed)
            result.b_a = np.zeros(3)
            if g_V is None:
                # no standstill: gravity from the alignment with lambda free, which does not
                # tilt g to explain the lambda0 error, and without the VO's start-up transient
                # (g_V is constant in V, so a later stretch of the window gives it as well)
                poses = self.aligner.settled(self._window)
                free = self.aligner.align(list(self._imu),
                                          poses if len(poses) >= 3 else self._window, None, None)
                if free is not None:
                    result.g_V = free.g_V
        self.alignment = result
        if (init.scale_check_s if fixed is not None else init.auto_check_s) > 0.0:
            # keep the data for the re-check
            imu = [s for s in self._imu if s.t_ns >= first.t_ns]
            earlier = [s for s in self._imu if s.t_ns < first.t_ns]
            imu[:0] = earlier[-1:]
            self.recheck.start(imu, self._window, g_V,
                               None if fixed is not None else result.rel_sigma)
        if fixed is not None and init.refine_configured_scale:
            result = self._refined(result)
        self._start_filter(result, metric_v0=fixed is not None)

    def _refined(self, a: AlignmentResult) -> AlignmentResult:
        """
        Return ``a`` with the configured lambda0 refined by one pass of the filter over the window.

        The filter is run over the start window from ``a`` (as :meth:`_start_filter` does), its
        lambda at the window's end read, and everything it did undone; ``a`` comes back with
        that lambda and the VO's velocity divided by it. The start that follows is the same
        filter re-linearised about a better lambda0, its std still ``sigma_s0``: the records
        the window's replay leaves are then not those of a lambda0 up to 30 % off (EuRoC V1_02's
        variety, 24 cases: fused ATE up to 3.2x the VO's -> 1.44x).
        """
        saved = (list(self._window), deque(self._imu), len(self.records),
                 self.stats.copy(),
                 list(self._pending), self.phase, self.init_ns, self._map_id,
                 self._last_jump_ns)
        self._start_filter(a, metric_v0=True)
        scale = self.filter.x.scale
        (self._window, self._imu, n, self.stats, self._pending, self.phase,
         self.init_ns, self._map_id, self._last_jump_ns) = saved
        self._end_gated_run()  # the pass's gated poses are undone with the rest
        del self.records[n:]
        self.filter = Eskf(self.options.filter, self.noise)
        return dataclasses.replace(a, scale=scale, v0_V=self._body_velocity_from_vo(scale))

    def _body_velocity_from_vo(self, scale: float) -> Array:
        """
        Return the body's velocity [m/s] in V at the first window pose (VO and lambda0).

        The VO gives the camera's velocity; the body's is v_C - R_VI (w_I x p_IC), with the
        gyro rate (less the standstill's bias) at that pose: the lever arm of a camera on the
        cab roof is metres, so a turn makes the two differ.
        """
        first = self._window[0]
        v_C = vo_velocity(self._window) / scale
        near = min(self._imu, key=lambda s: abs(s.t_ns - first.t_ns), default=None)
        if near is None:
            return v_C
        w_I = near.w - self._gyro_bias()
        R_VI = quat_to_rot(first.q_VC) @ quat_to_rot(self.q_IC).T
        return np.asarray(v_C - R_VI @ np.cross(w_I, self.p_IC), dtype=np.float64)

    def _restart_late(self, r: Restart) -> None:
        """
        Start the filter again from the alignment ``r.alignment`` over ``r.poses``, late in it.

        At its last keyframe at least ``init.auto_check_restart_lag_s`` before its end, with
        its velocity there; only the poses from there on are replayed. Started at the window's
        first pose instead, the new filter takes the old one's path through the window once
        more: on KITTI 00 from 150 s the old filter went from 15 % to 23 % off over the 8.8 s
        the batch puts 3 % off, and the one restarted at the first pose from the batch went to
        13 % again. Not at the very end: the last keyframe's velocity is the one the fewest
        equations hold, and a start there from KITTI 00's truth jumps at 308 s diverged (83 %
        off); 2 s earlier it did not.
        """
        a = r.alignment
        if a.keyframe_ns is None or a.keyframe_v_V is None:
            self._restart(a, r.poses, r.imu)  # (a solver without the keyframes' velocities)
            return
        late = a.keyframe_ns <= a.keyframe_ns[-1] - int(
            self.options.init.auto_check_restart_lag_s * 1e9)
        k = int(np.nonzero(late)[0][-1]) if np.any(late) else 0
        self._restart(dataclasses.replace(a, v0_V=a.keyframe_v_V[k].copy()),
                      [p for p in r.poses if p.t_ns >= a.keyframe_ns[k]], r.imu)

    def _restart(self, a: AlignmentResult, poses: list[PoseMeasurement],
                 imu: list[ImuSample]) -> None:
        """
        Start the filter again from ``a`` at ``poses[0]`` and replay ``poses`` with ``imu``.

        The world frame stays: the new filter starts at the old one's position and heading at
        that pose, so only what the old filter got wrong since then moves.
        """
        self._count("scale_restart")
        at = next((r for r in self.records if r.t_ns == poses[0].t_ns), None)
        out = self.records[-1] if self.records else None  # the newest output
        kept = self.stats.copy()
        td = self.filter.time_offset
        self.filter = Eskf(self.options.filter, self.noise)
        # the VO's clock offset goes on from the old filter's estimate (as a start: with its
        # prior std, since the replay sees the same poses again)
        self._td0 = td[0] if td is not None else 0.0
        self._cam_hist.clear()
        self._window = list(poses)
        self._imu = deque(imu)
        init_ns = self.init_ns
        self._replaying_after = self.records[-1].t_ns if self.records else None
        if at is None:
            self._start_filter(a, metric_v0=False)
        else:
            R = quat_to_rot(at.q_WI)
            self._start_filter(a, metric_v0=False, p_WI0=at.p_WI,
                               yaw0=math.atan2(R[1, 0], R[0, 0]))
        self._replaying_after = None
        self.init_ns = init_ns
        self.stats = kept
        f = self.filter
        if out is not None and f.state_at_update is not None \
                and f.state_at_update[0] == out.t_ns:
            # the output goes on from where it was: the new filter's world frame is moved so
            # that its position at the newest output's stamp is that output's (what the old
            # filter's lambda error put into the path since ``poses[0]`` stays behind, rather
            # than coming out as a jump)
            f.translate_world(out.p_WI - f.state_at_update[1].p_WI)

    def _start_filter(self, a: AlignmentResult, *, metric_v0: bool,
                      p_WI0: Array | None = None, yaw0: float = 0.0) -> None:
        """
        Start the filter at the first window pose from ``a`` and replay the window.

        ``metric_v0``: v0 is the VO's velocity divided by a configured lambda0 (so correlated
        with lambda) and lambda's std is ``sigma_s0``; else ``a`` solved v0 and lambda's std
        follows from the alignment's. The body starts at ``p_WI0`` [m] (default the origin) with
        heading ``yaw0`` [rad].
        """
        first = self._window[0]
        R_VI0 = quat_to_rot(first.q_VC) @ quat_to_rot(self.q_IC).T
        R_WV = world_from_vision(a.g_V, R_VI0, yaw0)
        f = self.filter
        x = NominalState()
        x.q_WI = rot_to_quat(R_WV @ R_VI0)
        x.p_WI = np.zeros(3) if p_WI0 is None else np.array(p_WI0, dtype=np.float64)
        x.v_WI = R_WV @ a.v0_V
        x.b_a = a.b_a.copy()
        x.b_g = self._gyro_bias().copy()
        x.s = math.log(a.scale)
        x.q_VW = rot_to_quat(R_WV.T)
        x.q_IC = self.q_IC.copy()
        x.p_IC = self.p_IC.copy()
        x.td = self._td0
        init = self.options.init
        if metric_v0:
            sigma_s = self.options.filter.sigma_s0
        else:
            sigma_s = max(init.align_sigma_inflation * a.rel_sigma, init.align_min_sigma_s)
        samples = [s for s in self._imu if s.t_ns >= first.t_ns]
        before = [s for s in self._imu if s.t_ns < first.t_ns]
        if before:  # start exactly at the first pose's stamp
            start = interpolate_imu(before[-1], samples[0], first.t_ns) if samples else before[-1]
        else:
            start = samples.pop(0)
        sig = f.default_sigmas(sigma_s)
        if self.static is None and self.gyro_bias_fit is not None:
            # the gyro bias from the VO's rotations: as uncertain as the fit, inflated as
            # lambda's is, and never below sigma_bg0
            sig[st.BG] = np.maximum(sig[st.BG], init.align_sigma_inflation * np.sqrt(
                np.diag(self.gyro_bias_fit.covariance)))
        if a.gravity_sigma > 0.0:
            # gravity from the alignment (no standstill): roll and pitch are as uncertain as
            # its gravity direction, inflated as lambda's is (the standstill's figure is not)
            sig[TH.start:TH.start + 2] = np.maximum(
                sig[TH.start:TH.start + 2], init.align_sigma_inflation * a.gravity_sigma)
        # with lambda0 given, v0 was measured in VO units: dv = -v0 ds (the automatic alignment
        # solved v0 against the IMU instead: no such coupling)
        f.initialize(start, x, sig, velocity_from_vo=metric_v0)
        f.anchor(first)  # also makes this state the first snapshot for delayed updates
        # the standstill hold may have gone on while the VO window filled: the records from the
        # first window pose on come from the filter proper now
        self.still.keep_records_before(first.t_ns)
        self.phase = Phase.RUNNING
        self.init_ns = self._window[-1].t_ns
        window = self._window[1:]
        self._window = []
        self._imu.clear()
        # replay: IMU samples and VO poses of the window in time order
        wi = 0
        for s in samples:
            if s.t_ns > f.t_ns:  # type: ignore[operator]
                f.propagate(s)
            while wi < len(window) and window[wi].t_ns <= s.t_ns:
                self._update(window[wi], replayed=True)
                wi += 1
        for pose in window[wi:]:
            self._pending.append(pose)

    def _update(self, pose: PoseMeasurement, *, replayed: bool) -> None:
        self._apply(pose, replayed=replayed)
        if self.recheck.active and not replayed:
            r = self.recheck.observe(pose, self.filter)
            if r is not None and r.late:
                self._restart_late(r)
            elif r is not None:
                self._restart(r.alignment, r.poses, r.imu)

    def _apply(self, pose: PoseMeasurement, *, replayed: bool) -> None:
        f = self.filter
        if self._map_id is not None and pose.map_id != self._map_id:
            self._map_id = pose.map_id
            self._end_gated_run()
            lam = self.new_map_scale(pose)
            # the new unit, measured (else lambda keeps its value, its variance opened)
            f.reanchor(pose, sigma_s=self.options.filter.reanchor_metric_sigma_s
                       if lam is not None else None, scale=lam)
            self.stats.reanchors += 1
            self._record(pose.t_ns, math.nan, True, replayed)
            return
        result = f.update_pose(pose)
        if result.accepted:
            self._end_gated_run()
            self.stats.updates += 1
            self.stats.nis_sum += result.nis
            if result.R is not None:
                self.stats.add_innovation(result.r, result.S, result.R)
        else:
            self.stats.rejected_updates += 1
            self._count(result.reason)
            if result.reason == "gated" and not self.options.filter.vo_relative:
                sigma = math.sqrt(float(np.trace(result.R[:3, :3])) / 3.0) \
                    if result.R is not None else 0.0
                self._gated.append((pose.p_VC.copy(), pose.p_VC - result.r[:3], sigma))
            fo = self.options.filter
            if f.consecutive_rejections < fo.max_consecutive_rejections:
                pass
            elif not self._gated_are_coherent():  # a faulty VO: coast on the IMU, keep V
                if not self._faulty_run:
                    self.stats.faulty_vo_runs += 1
                    self._faulty_run = True
            else:  # the VO jumped: re-anchor V on it
                self._end_gated_run()
                last, self._last_jump_ns = self._last_jump_ns, pose.t_ns
                # a second jump soon after the first: the filter, not the VO, is off (a
                # wrong lambda gates every update): lambda's variance is opened
                diverged = last is not None and pose.t_ns - last <= fo.diverged_window_s * 1e9
                f.reanchor(pose, new_map=False,
                           sigma_s=fo.reanchor_sigma_s if diverged else None)
                self.stats.reanchors += 1
        self._record(pose.t_ns, result.nis, result.accepted, replayed)

    def _end_gated_run(self) -> None:
        """Forget the current run of gated poses (an accepted pose, a re-anchor, a new map)."""
        self._gated.clear()
        self._faulty_run = False

    def _gated_are_coherent(self) -> bool:
        """
        Whether the last gated poses look like a VO jump (re-anchor) rather than a faulty VO.

        True without gated absolute poses to judge by (relative updates, other reasons).
        """
        if not self._gated:
            return True
        z = np.array([g[0] for g in self._gated])
        h = np.array([g[1] for g in self._gated])
        sigma = max(g[2] for g in self._gated)
        return jump_is_coherent(z, h, sigma, self.options.filter)

    def _record(self, t_ns: int, nis: float, accepted: bool, replayed: bool) -> None:
        """Record the state at the pose's stamp (not the newer, re-propagated one)."""
        if self._replaying_after is not None and t_ns <= self._replaying_after:
            return  # already output by the filter before the restart
        f = self.filter
        at = f.state_at_update
        if at is not None and at[0] == t_ns:
            x, sigma = at[1], at[2]
        else:
            x, sigma = f.x, f.sigma()
        mean = mean_sigma = None
        if self.options.filter.scale_wander_sigma > 0.0:
            mean = math.exp(x.m)
            mean_sigma = mean * float(sigma[st.M])
        self.records.append(FusionRecord(
            t_ns, x.p_WI.copy(), x.q_WI.copy(), x.v_WI.copy(), x.b_a.copy(), x.b_g.copy(),
            sigma, x.scale, x.scale * float(sigma[st.S]), nis, accepted, replayed, mean,
            mean_sigma))
        bound_records(self.records, self.keep_records)
