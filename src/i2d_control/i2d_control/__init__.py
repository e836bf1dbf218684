"""PID path follower: turns the planner's waypoint Path into speed and yaw-rate commands."""
