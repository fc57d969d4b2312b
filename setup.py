from glob import glob

from setuptools import find_packages, setup

package_name = "mems_ilc_ros"
NODES = ["stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder"]
# what the tests import beyond the runtime packages; colcon test runs pytest because it is listed here
TEST_REQUIRES = ["pytest", "pytest-xdist", "filterpy", "mcap", "mcap-ros2-support", "catkin_pkg"]

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml", "LICENSE"]),
        ("share/" + package_name + "/config/experiments", glob("config/experiments/*.yaml")),
        ("share/" + package_name + "/config/foxglove", glob("config/foxglove/*.json")),
        ("share/" + package_name + "/config/models", glob("config/models/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.xml")),
    ],
    install_requires=["setuptools"],
    tests_require=TEST_REQUIRES,  # what colcon (colcon-python-setup-py) reads for `colcon test`
    extras_require={"test": TEST_REQUIRES},  # pip install -e .[test]; newer colcon reads this too
    zip_safe=True,
    maintainer="mems_ilc_ros maintainers",
    maintainer_email="maintainers@mems-ilc-ros.org",
    description="Vision-based ILC of MEMS micropositioning stages as a ROS 2 node graph",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [f"{n} = {package_name}.{n}:main" for n in NODES]
        + ["mems-ilc = mems_ilc_ros.cli:entry"],
        # stage_node's devices (stage_driver.py): a lab's package adds its own to this group
        "mems_ilc_ros.stage_drivers": ["sim = mems_ilc_ros.sim_driver:SimDriver"],
    },
)
