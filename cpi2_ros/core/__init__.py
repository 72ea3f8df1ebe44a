"""The pure-numpy core of cpi2_ros: policies, exploration, learners, tasks and the rollout engine.

Nothing here imports ROS (``test/test_core_architecture.py`` checks it); the ROS layer in
:mod:`cpi2_ros.ros` calls these modules.
"""
