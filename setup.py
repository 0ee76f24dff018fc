"""ament_python package definition of vio_ros (also installable with plain pip)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "vio_ros"
console_scripts = {
    "vio_fuse": "vio_ros.tools.vio_fuse:main",
    "vio_sweep": "vio_ros.tools.vio_sweep:main",
    "vio_synth_imu": "vio_ros.tools.vio_synth_imu:main",
    "vio_demo": "vio_ros.tools.vio_demo:main",
    "vio_node": "vio_ros.ros.node_main:main",
    "malaga_to_bag": "vio_ros.tools.malaga_to_bag:main",
    "vio_replay": "vio_ros.ros.replay:main",
    "vio_simulate": "vio_ros.tools.vio_simulate:main",
    "vio_run": "vio_ros.tools.vio_run:main",
    "vio_calibrate": "vio_ros.tools.vio_calibrate:main",
    "vio_bag_demo": "vio_ros.tools.bag_demo:main",
}

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["py.typed"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        # shims so that `ros2 run vio_ros <tool>` finds the console scripts after `pip install .`
        ("lib/" + package_name, sorted(glob("lib/vio_ros/*"))),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="vio_ros maintainers",
    maintainer_email="maintainers@vio-ros.dev",
    description="Loosely coupled monocular visual-inertial odometry with metric scale (ESKF).",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={"console_scripts": [f"{k} = {v}" for k, v in console_scripts.items()]},
)
