"""ament_python package `agrl_ros`: the AGRL core, the scenarios (sim_bridge) and the topic contract (msg_spec)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "agrl_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["agrl_ros", "agrl_ros.*", "sim_bridge", "sim_bridge.*", "msg_spec", "msg_spec.*"]),
    package_data={PACKAGE: ["policies/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        # viewer layouts (docs/ros.md) and the example parameters file (launch params_file:=)
        (f"share/{PACKAGE}/config", glob("config/*.json") + glob("config/*.rviz") + glob("config/*.yaml")),
    ],
    # ROS, torch and highway-env are declared in package.xml (rosdep) and pinned in requirements.txt
    # (pip set-up); listing them here would let pip shadow a system ROS install.
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="agrl_ros maintainers",
    maintainer_email="agrl@example.com",
    description="AGRL decision node for ROS 2: PAE-KAN, LRP-KAN attribution, attribution-sensitivity exploration.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "agrl = agrl_ros.cli:main",
            "decision_node = agrl_ros.nodes.decision_node:main",
            "sim_bridge_node = agrl_ros.nodes.sim_bridge_node:main",
            "trainer_node = agrl_ros.nodes.trainer_node:main",
        ],
    },
)
