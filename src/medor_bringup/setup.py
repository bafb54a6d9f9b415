"""ament_python package medor_bringup: builds with colcon on a ROS 2 install and with pip -e in the venv."""

from setuptools import find_packages, setup

PACKAGE = "medor_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="MEDOR developers",
    maintainer_email="medor-dev@example.com",
    description="Runners of the MEDOR graph: medor-graph (start, watch and stop the sim-in-the-loop graph), medor-eval (the evaluation table), medor-compare (two set-ups on the same test states), medor-record and medor-replay (rosbag2 MCAP bags with rosbags).",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "medor-graph = medor_bringup.graph:main",
        "medor-eval = medor_bringup.eval:main",
        "medor-compare = medor_bringup.compare:main",
        "medor-record = medor_bringup.record:main",
        "medor-replay = medor_bringup.replay:main",
    ]},
)
