from glob import glob

from setuptools import find_packages, setup

package_name = "lfl_nodes"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={"lfl_nodes.nodes": ["fastdds_profile.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    # SB3 only for nodes/sb3.py (LfLCallback, the learner's backend: sb3); scripts/setup installs it.
    extras_require={"sb3": ["stable-baselines3>=2.3"]},
    zip_safe=True,
    maintainer="lfl",
    maintainer_email="lfl@example.com",
    description="Learning from a Learner: core and ROS 2 nodes",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "learner = lfl_nodes.nodes.learner:main",
            "observer = lfl_nodes.nodes.observer:main",
            "observer_policy = lfl_nodes.nodes.observer_policy:main",
            "observer_status = lfl_nodes.nodes.observer_status:main",
            "bag_record = lfl_nodes.nodes.bag_tools:record_main",
            "bag_replay = lfl_nodes.nodes.bag_tools:replay_main",
            "bag_info = lfl_nodes.nodes.bag_tools:info_main",
            "bag_observer = lfl_nodes.nodes.bag_observer:main",
            "bag_recover = lfl_nodes.nodes.bag_tools:recover_main",
            "bag_import = lfl_nodes.nodes.bag_convert:import_main",
            "bag_export = lfl_nodes.nodes.bag_convert:export_main",
            "observer_train = lfl_nodes.nodes.observer_train:main",
        ],
    },
)
