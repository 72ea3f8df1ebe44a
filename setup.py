"""Packaging for cpi2_ros (ROS 2 ament_python package, also pip-installable).

Two ways to install:

* ROS 2 workspace: ``colcon build`` (build type ``ament_python``, see
  package.xml). Console scripts go to ``<install>/lib/cpi2_ros`` (setup.cfg) so
  that ``ros2 run cpi2_ros <executable>`` and launch files find them.
* Plain venv: ``pip install -e '.[test,ros,fast]'``. Console scripts go to the
  venv's ``bin/`` (see the note in setup.cfg about why this still works).
"""

from glob import glob
import os

from setuptools import find_packages
from setuptools import setup

package_name = 'cpi2_ros'
_here = os.path.dirname(os.path.abspath(__file__))


def _data_files():
    files = [
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ]
    # data_files sources must be paths relative to the project root (absolute
    # ones are rejected in wheels), so glob relative to setup.py's directory.
    for subdir, pattern in (
        ('launch', '*.launch.py'),
        ('config', '*.yaml'),
        ('config/presets', '*.yaml'),
        ('config/foxglove', '*.json'),
        ('studies', '*.yaml'),
    ):
        matches = sorted(glob(os.path.join(subdir, pattern), root_dir=_here))
        if matches:
            files.append((os.path.join('share', package_name, subdir), matches))
    return files


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(
        include=['cpi2_ros', 'cpi2_ros.*', 'msg_helpers', 'msg_helpers.*'],
        exclude=['test', 'test.*'],
    ),
    data_files=_data_files(),
    python_requires='>=3.10',
    install_requires=[
        'numpy',
        'pyyaml',
        'matplotlib',
        'tqdm',
        'mcap',
        'mcap-ros2-support',
    ],
    extras_require={
        'test': [
            'pytest',
            'hypothesis',
            'ruff',
            'rosbags',
            'psutil',
            'colcon-core',
            'colcon-ros',
        ],
        # The ROS 2 Python wheels on PyPI. Kept as an extra (not in
        # install_requires) so that a system ROS install (apt, sourced
        # /opt/ros/<distro>) is not shadowed by, or fought over with, pip.
        'ros': [
            'ros-rclpy[fastrtps]',
            'ros-std-msgs',
            'ros-geometry-msgs',
            'ros-rosgraph-msgs',
        ],
        'fast': [
            'numba',
            'isal',
        ],
    },
    zip_safe=True,
    maintainer='cpi2_ros developers',
    maintainer_email='cpi2_ros@example.com',
    keywords=['ROS'],
    classifiers=[
        'Intended Audience :: Developers',
        'Intended Audience :: Science/Research',
        'Programming Language :: Python :: 3',
        'Topic :: Scientific/Engineering',
    ],
    description=(
        'C-PI²: learning variable-impedance skills (trajectory + full coupled '
        'stiffness) by policy search, on a ROS 2 graph'
    ),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'cpi2 = cpi2_ros.cli:main',
            'simulator_node = cpi2_ros.ros.simulator_node:main',
            'impedance_controller_node = cpi2_ros.ros.impedance_controller_node:main',
            'learner_node = cpi2_ros.ros.learner_node:main',
            'worker = cpi2_ros.ros.worker:main',
            'engine_worker = cpi2_ros.ros.engine_worker_node:main',
        ],
    },
)
