"""Shared ROS helpers of the Imagine-2-Drive stack: the loopback-only DDS profile and environment, image and time conversions, the node main() and stamp pairing."""
