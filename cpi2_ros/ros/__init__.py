"""ROS 2 layer of cpi2_ros: nodes, bags and graph helpers."""
