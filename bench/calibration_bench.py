"""
vio_calibrate's accuracy (part of make bench): renders with a known error, and the GoPro clips.

Each render is a calibration dance (turns about all axes) with the camera 40 ms (or -30 ms)
behind the IMU; vio_calibrate starts from a camera yaml whose rotation is 3 deg off and whose
focal length is 20 % long. Keys ``calib_<case>_offset_error_ms``, ``_rotation_error_deg``,
``_focal_error_pct`` (targets: 2 ms, 0.3 deg, 2 %). The GoPro clips report what it finds
(``calib_gopro_<clip>_time_offset_ms``, ``_fx``, ``_reliable``): no truth there.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vio_ros.core.io.formats import CameraConfig, read_camera_yaml, write_camera_yaml
from vio_ros.tools import vio_calibrate, vio_simulate
from vio_ros.tools.datasets import data_dir

FISHEYE = CameraConfig(T_BS=np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]]),
                       intrinsics=np.array([390.34, 390.03, 428.44, 242.63]),
                       distortion=np.array([0.04262, 0.03617, -0.0338, 0.01248]),
                       resolution=(854, 480), rate_hz=20.0, distortion_model="equidistant")


def _case(d: Path, name: str, sim_args: list[str], offset_s: float) -> dict[str, float]:
    sim = d / name
    assert vio_simulate.main(["--motion", "dance", "--duration", "25", "--noise", "1.0",
                              "--time-offset", str(offset_s), *sim_args, "--out", str(sim)]) == 0
    true = read_camera_yaml(sim / "mav0" / "cam0" / "sensor.yaml")
    wrong = read_camera_yaml(sim / "mav0" / "cam0" / "sensor.yaml")
    dR = Rotation.from_rotvec(np.radians(3.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    wrong.T_BS[:3, :3] = true.T_BS[:3, :3] @ dR
    wrong.intrinsics[:2] *= 1.2
    write_camera_yaml(d / f"{name}_wrong.yaml", wrong)
    out = d / f"{name}_cam.yaml"
    assert vio_calibrate.main(["--dataset", str(sim), "--camera-config",
                               str(d / f"{name}_wrong.yaml"), "--out", str(out)]) == 0
    cal = read_camera_yaml(out)
    rot = Rotation.from_matrix(cal.T_BS[:3, :3].T @ true.T_BS[:3, :3]).as_rotvec()
    return {f"calib_{name}_offset_error_ms": abs(cal.time_offset_s - offset_s) * 1e3,
            f"calib_{name}_rotation_error_deg": math.degrees(float(np.linalg.norm(rot))),
            f"calib_{name}_focal_error_pct": 100 * abs(cal.intrinsics[0] / true.intrinsics[0]
                                                       - 1.0)}


def run() -> dict[str, float]:
    """Both renders, then the GoPro clips if VIO_DATA_DIR has them."""
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        write_camera_yaml(d / "fisheye.yaml", FISHEYE)
        out.update(_case(d, "vga_radtan", ["--camera", "vga", "--seed", "2"], 0.040))
        out.update(_case(d, "gopro_like_fisheye", ["--camera-config", str(d / "fisheye.yaml"),
                                                   "--seed", "4"], -0.030))
        # the MAX clip is electronically stabilised: also with its IORI undone
        for clip, key, iori in (("gopro_karma", "gopro_karma", None),
                                ("gopro_max", "gopro_max", None),
                                ("gopro_max", "gopro_max_iori", "reference/iori.csv")):
            root = data_dir() / clip
            if not (root / "mav0" / "imu0" / "data.csv").is_file():
                continue
            cam = d / f"{key}.yaml"
            extra = [] if iori is None else ["--image-orientation", str(root / iori)]
            assert vio_calibrate.main(["--dataset", str(root), "--out", str(cam), *extra]) == 0
            rep = json.loads((d / f"{key}_calibration.json").read_text())
            out[f"calib_{key}_time_offset_ms"] = 1e3 * rep["time_offset_s"]
            out[f"calib_{key}_fx"] = rep["fx"]
            out[f"calib_{key}_rotation_change_deg"] = rep["rotation_change_deg"]
            out[f"calib_{key}_relative_residual"] = rep["relative_residual"]
            out[f"calib_{key}_reliable"] = float(rep["reliable"])
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the figures (no arguments but --help)."""
    from bench import print_figures  # (as run_renders takes run_worlds: inside the function)

    return print_figures(run, 44, __doc__, argv)


if __name__ == "__main__":
    from vio_ros.tools.common import cli

    raise SystemExit(cli(main, "calibration_bench")())
