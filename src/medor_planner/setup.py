"""ament_python package medor_planner: builds with colcon on a ROS 2 install and with pip -e in the venv."""

from setuptools import find_packages, setup

PACKAGE = "medor_planner"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", ["config/planner.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="MEDOR developers",
    maintainer_email="medor-dev@example.com",
    description="Random-shooting pick-and-place planner over predicted mesh rollouts: action sampler, rewards, the pure decision loop, planner_node.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "planner_node = medor_planner.planner_node:main",
    ]},
)
