"""Figures a user looks at (thesis figs 5.3-5.6 and 5.11). matplotlib with the Agg back-end."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vio_ros.core.evaluation.alignment import umeyama
from vio_ros.core.evaluation.fusion import (
    FusionInputs,
    FusionResult,
    common_camera_positions,
    yaw_series,
)
from vio_ros.core.geometry import Array
from vio_ros.core.state import BA, BG


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    """Lay out, write atomically (temporary name, then rename) and close the figure."""
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    _plt().close(fig)
    return path


def _decorate(ax: Any) -> None:
    ax.legend()
    ax.grid(True)


def fusion_plots(result: FusionResult, inputs: FusionInputs, out: Path,
                 true_scale: float | None) -> list[Path]:
    """Write scale.png, topview.png, biases.png, speed_yaw.png into ``out``; return the paths."""
    plt = _plt()
    recs = [r for r in result.records if not r.replayed]
    if not recs:
        return []
    t0 = result.pipeline.first_vo_ns or recs[0].t_ns
    t = np.array([(r.t_ns - t0) * 1e-9 for r in recs])
    lam = np.array([r.scale for r in recs])
    sig = np.array([r.scale_sigma for r in recs])
    paths = []

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, lam, label="λ estimate")
    ax.fill_between(t, lam - 3 * sig, lam + 3 * sig, alpha=0.25, label="±3σ")
    if true_scale is not None:
        ax.axhline(true_scale, color="k", ls="--", label=f"true λ = {true_scale:.4f}")
    ax.set_xlabel("time since first VO pose [s]")
    ax.set_ylabel("scale λ [VO units / m]")
    _decorate(ax)
    paths.append(_save(fig, out / "scale.png"))

    fig, ax = plt.subplots(figsize=(7, 7))
    fused = np.array([r.p_WI for r in result.records])
    ax.plot(fused[:, 0], fused[:, 1], label="fused")
    if inputs.gt is not None:
        gt = inputs.gt
        m = (gt.t_ns >= result.records[0].t_ns) & (gt.t_ns <= result.records[-1].t_ns)
        if m.sum() >= 3:
            g = gt.interpolate(np.array([r.t_ns for r in result.records
                                         if gt.t_ns[0] <= r.t_ns <= gt.t_ns[-1]]))
            f_in = np.array([r.p_WI for r in result.records
                             if gt.t_ns[0] <= r.t_ns <= gt.t_ns[-1]])
            a = umeyama(g.p, f_in, with_scale=False)  # ground truth into the fused frame
            gp = a.apply(g.p)
            ax.plot(gp[:, 0], gp[:, 1], "k--", label="ground truth (SE3-aligned)")
            vo_c, gt_c = common_camera_positions(result.vo, gt, inputs.camera)
            b = umeyama(vo_c, gt_c, with_scale=True)
            vp = a.apply(b.apply(vo_c))
            ax.plot(vp[:, 0], vp[:, 1], ":", label="VO scaled back (Sim3)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.axis("equal")
    _decorate(ax)
    paths.append(_save(fig, out / "topview.png"))

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, sl, name, unit in ((axes[0], BA, "accelerometer bias", "m/s²"),
                               (axes[1], BG, "gyro bias", "rad/s")):
        val = np.array([(r.b_a if sl is BA else r.b_g) for r in recs])
        s = np.array([r.sigma[sl] for r in recs])
        for i, c in enumerate("xyz"):
            line = ax.plot(t, val[:, i], label=c)[0]
            ax.fill_between(t, val[:, i] - 3 * s[:, i], val[:, i] + 3 * s[:, i],
                            color=line.get_color(), alpha=0.15)
        ax.set_ylabel(f"{name} [{unit}]")
        _decorate(ax)
    axes[1].set_xlabel("time since first VO pose [s]")
    paths.append(_save(fig, out / "biases.png"))

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    speed = np.array([np.linalg.norm(r.v_WI) for r in recs])
    axes[0].plot(t, speed)
    axes[0].set_ylabel("speed [m/s]")
    axes[0].grid(True)
    yaw = np.degrees(np.unwrap(yaw_series(recs)))
    yaw_sig = np.degrees(np.array([r.sigma[8] for r in recs]))
    axes[1].plot(t, yaw)
    axes[1].fill_between(t, yaw - 3 * yaw_sig, yaw + 3 * yaw_sig, alpha=0.25)
    axes[1].set_ylabel("yaw [deg]")
    axes[1].set_xlabel("time since first VO pose [s]")
    axes[1].grid(True)
    paths.append(_save(fig, out / "speed_yaw.png"))
    return paths


def sweep_plot(curves: Sequence[tuple[str, Array, Array]], path: Path) -> None:
    """Relative scale error |λ/λ_true - 1| over time for every case (thesis fig. 5.11)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 5))
    for label, t, rel in curves:
        ax.plot(t, rel * 100.0, lw=0.8, alpha=0.7, label=label)
    ax.axhline(5.0, color="k", ls="--", lw=1)
    ax.axhline(2.0, color="k", ls=":", lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("time since first VO pose [s]")
    ax.set_ylabel("|λ / λ_true − 1| [%]")
    ax.set_title(f"scale convergence, {len(curves)} cases (dashed 5 %, dotted 2 %)")
    ax.grid(True, which="both", alpha=0.3)
    _save(fig, path)
