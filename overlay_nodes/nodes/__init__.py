"""Thin rclpy shells around the pure core: one Node subclass and one main() per module."""
