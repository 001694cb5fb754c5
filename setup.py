"""ament_python package scalecomm_ros: the libraries sim_world and policies, and the ROS nodes.

Built three ways, all from this file: ``pip install -e .`` (the venv), ``colcon build`` in a ROS 2
workspace, and a plain wheel. setup.cfg sends the executables to ``lib/scalecomm_ros`` so that
``ros2 run scalecomm_ros agent --id 3`` finds them in a workspace.
"""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "scalecomm_ros"
HERE = Path(__file__).resolve().parent

# ROS executable name -> "module:function"; `scalecomm` is the multi-verb CLI that dispatches to
# the same functions. An executable is declared only once its module exists, so that a build never
# installs a script that cannot import.
EXECUTABLES = {
    "scalecomm": "scalecomm_ros.cli:main",
    "sim": "scalecomm_ros.sim_node:main",
    "agent": "scalecomm_ros.agent_node:main",
    "agents": "scalecomm_ros.agent_node:main_many",
    "keygen": "scalecomm_ros.keygen:main",
    "trainer": "scalecomm_ros.trainer_node:main",
    "launch": "scalecomm_ros.launcher:main",
    "bandwidth": "scalecomm_ros.bandwidth:main",
    "record": "scalecomm_ros.recorder:main",
    "topic": "scalecomm_ros.topic_tools:main",
    "dashboard": "scalecomm_ros.dashboard:main",
}


def _module_exists(target: str) -> bool:
    module = target.split(":")[0]
    return (HERE / (module.replace(".", "/") + ".py")).is_file()


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["scalecomm_ros*", "sim_world*", "policies*"]),
    package_data={
        "sim_world": ["scenarios/*.yaml"],
        "policies": ["default_policy/*.pt"],
        "scalecomm_ros": ["dashboard_page/*"],  # the dashboard's page: served as it is
    },
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        # every node parameter with its default: --ros-args --params-file .../warehouse.yaml
        (f"share/{PACKAGE}/config", ["config/warehouse.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="SCALE-COMM maintainers",
    maintainer_email="maintainers@scalecomm.example.org",
    description="SCALE-COMM decentralised multi-robot warehouse stack",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            f"{name} = {target}" for name, target in EXECUTABLES.items() if _module_exists(target)
        ],
    },
)
