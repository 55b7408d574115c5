"""lfl: Learning from a Learner (Jacq et al., ICML 2019) as a ROS 2 system.

``lfl_nodes.core`` is ROS-free (numpy/torch); ``lfl_nodes.nodes`` holds the thin rclpy adapters.
"""
