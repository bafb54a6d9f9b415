"""ament_python package medor_sim_bridge: builds with colcon on a ROS 2 install and with pip -e in the venv."""

from setuptools import find_packages, setup

PACKAGE = "medor_sim_bridge"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", ["config/sim.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="MEDOR developers",
    maintainer_email="medor-dev@example.com",
    description="Simulated cloth world standing in for the camera and the gripper: procedural garments, cloth simulation, depth rendering, episodes, data collection, sim_node.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "medor-garments = medor_sim_bridge.garments_cli:main",
        "sim_node = medor_sim_bridge.sim_node:main",
        "medor-collect = medor_sim_bridge.collect:main",
        "medor-test-states = medor_sim_bridge.episodes:main",
    ]},
)
