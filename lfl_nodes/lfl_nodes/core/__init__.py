"""ROS-free core of lfl. Nothing under this package may import rclpy."""
