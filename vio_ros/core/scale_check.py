"""
lambda0 and its re-check: the VO-IMU alignment as the pipeline runs it, and the batch re-check.

:class:`Aligner` runs :func:`vio_ros.core.initialization.align` (or its errors-in-variables
free variant) with the configured noise model and one preintegration cache, and says whether a
free-lambda result is good enough to start the filter. :class:`ScaleRecheck` keeps the data
since the filter start and, as the VO poses come, solves the alignment again over them; when
the running filter's lambda and the batch's differ, it returns a :class:`Restart` that
:class:`vio_ros.core.pipeline.FusionPipeline` carries out (a new filter, the data replayed).
Once per start: a restarted filter differs from the batch by its own model.

Both re-checks, in s = ln(lambda):

- a configured lambda0 (``InitOptions.scale_check_s``): the filter restarts when its s lies more
  than ``scale_check_sigmas`` of the batch's relative std from the batch's (then, with
  ``auto_check_s`` > 0, the automatic re-check follows the restarted filter);
- an automatic lambda0 (``auto_check_s``): once the batch is ``auto_check_gain`` times more
  precise than the start's alignment, the restart comes when d^2 > chi2_1(p) (sigma_a^2 +
  sigma_f^2), late in the window (:attr:`Restart.late`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from vio_ros.core import state as st
from vio_ros.core.eskf import NS, Eskf, ImuSample
from vio_ros.core.geometry import Array
from vio_ros.core.initialization import (
    AlignmentResult,
    PreintegrationCache,
    align,
    align_vo_observed,
)
from vio_ros.core.measurement import PoseMeasurement
from vio_ros.core.options import PipelineOptions


@dataclass
class ScaleCheck:
    """
    The batch re-check of lambda0 (``InitOptions.scale_check_s``; automatic: ``auto_check_s``).

    At ``t_ns`` the free-lambda VO-IMU alignment over the data since the filter start gave
    ``alignment_scale`` +- ``alignment_sigma``; the running filter had ``filter_scale`` +-
    ``filter_sigma``. ``restarted``: the filter was re-solved from the alignment.
    """

    t_ns: int
    filter_scale: float
    filter_sigma: float
    alignment_scale: float
    alignment_sigma: float
    restarted: bool


@dataclass
class Restart:
    """
    Start the filter again from ``alignment`` over ``poses``, with ``imu`` (the data to replay).

    ``late``: at the alignment's last keyframe at least ``auto_check_restart_lag_s`` before the
    window's end (the automatic re-check), else at ``poses[0]``.
    """

    alignment: AlignmentResult
    poses: list[PoseMeasurement]
    imu: list[ImuSample]
    late: bool


class Aligner:
    """
    The VO-IMU alignment with the configured noise model (``InitOptions.align_*``).

    ``q_IC`` / ``p_IC``: the camera in the IMU frame; ``gyro_bias()``: the gyro bias [rad/s]
    (3,) to integrate with, read at every call (the standstill's, zeros without one).
    """

    def __init__(self, options: PipelineOptions, q_IC: Array, p_IC: Array,
                 gyro_bias: Callable[[], Array]) -> None:
        """Keep the options, the extrinsics and one preintegration cache for every call."""
        self.options = options
        self.q_IC = q_IC
        self.p_IC = p_IC
        self._gyro_bias = gyro_bias
        self._preintegrated: PreintegrationCache = {}  # the last alignment's IMU pairs

    def align(self, imu: list[ImuSample], poses: list[PoseMeasurement], fixed: float | None,
              g_V: Array | None, vo_observed: bool | None = None) -> AlignmentResult | None:
        """
        Align ``poses`` with ``imu``: lambda free (``fixed`` None) or fixed [VO units/m].

        ``g_V`` (3,): gravity in V when known (a standstill), else solved. ``vo_observed``: the
        errors-in-variables free solver (default ``InitOptions.align_vo_observed``).
        """
        init = self.options.init
        if vo_observed is None:
            vo_observed = init.align_vo_observed
        solver = align_vo_observed if vo_observed else align
        return solver(imu, poses, q_IC=self.q_IC, p_IC=self.p_IC, b_g=self._gyro_bias(),
                      gravity=self.options.filter.gravity,
                      accel_bias_prior=init.align_accel_bias_prior, fixed_scale=fixed,
                      g_V_fixed=g_V, position_sigma_floor=init.align_position_sigma,
                      velocity_sigma=init.align_velocity_sigma,
                      keyframe_interval_s=init.align_keyframe_interval_s,
                      preintegration_cache=self._preintegrated)

    def settled(self, poses: list[PoseMeasurement]) -> list[PoseMeasurement]:
        """Return the poses from ``vo_settle_s`` after the first on (no VO start-up transient)."""
        settled = poses[0].t_ns + int(self.options.init.vo_settle_s * 1e9)
        return [p for p in poses if p.t_ns >= settled]

    def confident(self, a: AlignmentResult, poses: list[PoseMeasurement]) -> bool:
        """Tell whether a free-lambda alignment can start the filter: precise, fitting, moving."""
        init = self.options.init
        disp_m = float(np.linalg.norm(poses[-1].p_VC - poses[0].p_VC)) / a.scale
        return a.rel_sigma < init.align_target_rel_sigma \
            and a.residual_rms_m < init.align_max_residual \
            and disp_m >= init.align_min_displacement_m


class ScaleRecheck:
    """The re-check of lambda0 over the data since the filter start (see the module)."""

    def __init__(self, aligner: Aligner) -> None:
        """Start idle: :meth:`start` gives it the filter start's data."""
        self.aligner = aligner
        self.init = aligner.options.init
        self.scale_check: ScaleCheck | None = None  # lambda0's re-check (configured or auto)
        # the automatic re-check that follows a configured lambda0's restart
        self.scale_recheck: ScaleCheck | None = None
        self._imu: list[ImuSample] | None = None
        self._vo: list[PoseMeasurement] = []
        self._g_V: Array | None = None
        self._last_ns = 0
        self._auto_sigma: float | None = None  # automatic: the start's relative std

    @property
    def active(self) -> bool:
        """Tell whether the re-check still waits for its verdict."""
        return self._imu is not None

    def start(self, imu: list[ImuSample], window: list[PoseMeasurement], g_V: Array | None,
              auto_sigma: float | None) -> None:
        """
        Keep the filter start's data: ``imu`` from just before ``window[0]`` on, the window.

        ``g_V``: the start's gravity in V (None: solved again); ``auto_sigma``: the automatic
        start's relative std of lambda (None: lambda0 was configured).
        """
        self._imu = imu
        self._vo = list(window)
        self._g_V = g_V
        self._auto_sigma = auto_sigma

    def add_imu(self, sample: ImuSample) -> None:
        """Keep an IMU sample that came after the filter start (while the re-check is on)."""
        if self._imu is not None:
            self._imu.append(sample)

    def stop(self) -> None:
        """Drop the data: no more re-checks."""
        self._imu = None
        self._vo = []
        self._auto_sigma = None

    def observe(self, pose: PoseMeasurement, f: Eskf) -> Restart | None:
        """
        Take the VO pose the running filter ``f`` just applied; return a restart, or None.

        A pose of another map stops the re-check, as does the end of its time budget.
        """
        init = self.init
        assert self._imu is not None
        if pose.map_id != self._vo[0].map_id:
            self.stop()
            return None
        if pose.t_ns > self._vo[-1].t_ns:  # (the window's last poses come again)
            self._vo.append(pose)
        start = self._vo[0].t_ns
        auto = self._auto_sigma is not None
        if (pose.t_ns - start) * NS > (init.auto_check_s if auto else init.scale_check_s):
            self.stop()
            return None
        return self._automatic(pose, f) if auto else self._configured(pose, f)

    def _configured(self, pose: PoseMeasurement, f: Eskf) -> Restart | None:
        """
        Re-check a configured lambda0 with the free-lambda alignment over the data since the start.

        A filter started from a wrong lambda0 converges slowly where the motion carries little
        scale information (a car at constant speed): its linearised lambda-v coupling bends away
        from the true v = v_VO / lambda. Once the batch alignment over the same data is confident,
        and the running lambda lies outside ``scale_check_sigmas`` of it, the filter is started
        again from the alignment (as the automatic mode does) and the data are replayed.
        """
        init = self.init
        assert self._imu is not None
        poses = self.aligner.settled(self._vo)  # as for the automatic lambda0
        if not poses or (pose.t_ns - poses[0].t_ns) * NS < init.align_min_window_s \
                or pose.t_ns - self._last_ns < 250_000_000:
            return None
        self._last_ns = pose.t_ns
        a = self.aligner.align(self._imu, poses, None, self._g_V)  # g_V: V is fixed
        if a is None or not self.aligner.confident(a, poses):
            return None
        s_f, sigma_f = f.x.s, float(f.sigma()[st.S])
        restart = abs(s_f - math.log(a.scale)) > init.scale_check_sigmas * a.rel_sigma
        self.scale_check = ScaleCheck(pose.t_ns, f.x.scale, f.x.scale * sigma_f, a.scale,
                                      a.scale_sigma, restart)
        decision = Restart(a, poses, self._imu, late=False) if restart else None
        if restart and init.auto_check_s > 0.0:
            # the restarted filter started from a short window's alignment, as an automatic
            # lambda0 does: the same re-check follows (KITTI 00 from 150 s, offsets 0.8 and
            # 1.3: t5 18-20 s without it, 8.6 s with it)
            self._auto_sigma = a.rel_sigma
        else:
            self.stop()  # once: a restarted filter differs from the batch by its own model
        return decision

    def _automatic(self, pose: PoseMeasurement, f: Eskf) -> Restart | None:
        """
        Re-check an automatic lambda0 with the alignment over the window grown since.

        A short window's alignment can be far off where the motion carries little scale
        information (a car cruising, then braking gently), and the filter started from it
        follows its own linearisation through the window rather than the data: KITTI 00 from
        150 s started 15 % off (relative std 9 %) and was 23 % off at 8.8 s, where the batch
        over the same 8.8 s is 3 % off. So the alignment (errors-in-variables free,
        :func:`align_vo_observed`) is run again over the whole window as it grows; once it is
        ``auto_check_gain`` times more precise than the start's and fits, the running lambda
        is tested against it, d^2 > chi2_1(p) (sigma_a^2 + sigma_f^2) in s = ln(lambda), and
        when they differ the filter starts again from it late in the window
        (:attr:`Restart.late`). Once, as for a configured lambda0.
        """
        init = self.init
        assert self._imu is not None and self._auto_sigma is not None
        poses = self._vo  # as the start's alignment saw them (no settling again)
        if pose.t_ns - self._last_ns < 250_000_000:
            return None
        self._last_ns = pose.t_ns
        # the errors-in-variables-free solver: over a long window at a low speed the default
        # one's lambda grows too large (+20 % on the 5 m/s, 30 m street), not better
        a = self.aligner.align(self._imu, poses, None, self._g_V, vo_observed=True)
        if a is None or not self.aligner.confident(a, poses) \
                or a.rel_sigma * init.auto_check_gain > self._auto_sigma:
            return None
        s_f, sigma_f = f.x.s, float(f.sigma()[st.S])
        d2 = (s_f - math.log(a.scale)) ** 2
        reset = d2 > float(chi2.ppf(init.auto_check_probability, 1)) * (
            a.rel_sigma**2 + sigma_f**2)
        check = ScaleCheck(pose.t_ns, f.x.scale, f.x.scale * sigma_f, a.scale, a.scale_sigma,
                           reset)
        if self.scale_check is None:
            self.scale_check = check
        else:  # after a configured lambda0's restart
            self.scale_recheck = check
        decision = Restart(a, poses, self._imu, late=True) if reset else None
        self.stop()
        return decision
