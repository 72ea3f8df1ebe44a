"""The graph's logic as plain Python.

No rclpy, no DDS (the ROS 2 nodes in :mod:`cpi2_ros.ros` adapt it).

:mod:`~cpi2_ros.graph.protocol` holds the constants the nodes, the bag tools and the tests share.
"""
