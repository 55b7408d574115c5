"""Thin rclpy adapters: convert messages to numpy, validate, call the core, publish."""
