"""ament_python package medor_perception: builds with colcon on a ROS 2 install and with pip -e in the venv."""

from setuptools import find_packages, setup

PACKAGE = "medor_perception"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", ["config/perception.yaml"]),
        ("share/" + PACKAGE + "/models", ["models/perception_cpu_shirt.pt", "models/perception_cpu_trousers.pt"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="MEDOR developers",
    maintainer_email="medor-dev@example.com",
    description="Garment mesh reconstruction from one depth image (GarmentNets-style) with test-time fine-tuning, perception_node.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "perception_node = medor_perception.perception_node:main",
        "medor-train-perception = medor_perception.train:main",
    ]},
)
