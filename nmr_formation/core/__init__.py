"""The functional core: kinematics, references, control laws, observers and the formation digraph.

Nothing in this package imports ROS.  Units are SI and angles radians throughout (REP 103).
"""
