"""ament_python package medor_dynamics: builds with colcon on a ROS 2 install and with pip -e in the venv."""

from setuptools import find_packages, setup

PACKAGE = "medor_dynamics"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", ["config/dynamics.yaml", "config/xpbd_calibrated.yaml",
                                          "config/xpbd_calibrated_denim.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="MEDOR developers",
    maintainer_email="medor-dev@example.com",
    description="Mesh dynamics for cloth: graph building, GNN and XPBD models, batched rollouts, dynamics_node.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "medor-train-dynamics = medor_dynamics.train:main",
        "medor-calibrate-xpbd = medor_dynamics.calibrate:main",
        "dynamics_node = medor_dynamics.dynamics_node:main",
    ]},
)
