# Copyright 2025 cpi2_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Bring up the C-PI² graph: simulator, impedance controller and learner.

Usage::

    ros2 launch cpi2_ros cpi2.launch.py
    ros2 launch cpi2_ros cpi2.launch.py task:=via-points algorithm:=cpi2 \
        namespace:=run1 params_file:=/path/to/cpi2.yaml

The simulator publishes /clock, so the controller and the learner run on
simulated time (use_sim_time: true). The parameters file is loaded first and
the launch arguments are applied on top of it; write its node sections with
the ``/**:`` wildcard (or the nodes' names) so that they match under any
namespace.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_params_file = os.path.join(
        get_package_share_directory('cpi2_ros'), 'config', 'cpi2.yaml')

    namespace = LaunchConfiguration('namespace')
    params_file = LaunchConfiguration('params_file')
    task = LaunchConfiguration('task')
    algorithm = LaunchConfiguration('algorithm')

    return LaunchDescription([
        DeclareLaunchArgument(
            'namespace', default_value='',
            description='Namespace for all cpi2_ros nodes'),
        DeclareLaunchArgument(
            'params_file', default_value=default_params_file,
            description='Full path to the ROS 2 parameters file for all nodes'),
        DeclareLaunchArgument(
            'task', default_value='via-points',
            description='Task to learn (e.g. via-points)'),
        DeclareLaunchArgument(
            'algorithm', default_value='cpi2',
            description='Policy-search algorithm run by the learner (e.g. cpi2)'),

        Node(
            package='cpi2_ros', executable='simulator_node',
            namespace=namespace, output='screen', emulate_tty=True,
            parameters=[params_file]),
        Node(
            package='cpi2_ros', executable='impedance_controller_node',
            namespace=namespace, output='screen', emulate_tty=True,
            parameters=[params_file, {'use_sim_time': True}]),
        Node(
            package='cpi2_ros', executable='learner_node',
            namespace=namespace, output='screen', emulate_tty=True,
            parameters=[params_file, {
                'use_sim_time': True,
                'task': task,
                'algorithm': algorithm,
            }]),
    ])
