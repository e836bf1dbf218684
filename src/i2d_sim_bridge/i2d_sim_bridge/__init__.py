"""Simulator bridge over highway-env: a ROS-free driving environment with a front pinhole camera and the paper reward, the sim_bridge node, and the rosbag2 bag_recorder."""
