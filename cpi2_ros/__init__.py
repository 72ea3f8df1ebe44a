"""cpi2_ros.

C-PI², PI² and PoWER for variable-impedance skills, in-process (core) and on ROS 2 (ros).
"""
