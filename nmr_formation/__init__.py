"""nmr_formation: leader-follower formation control of unicycle robots (after Yousuf, Robotica 2019).

`nmr_formation.core` holds the mathematics with no ROS import; `nmr_formation.nodes` the thin ROS 2 shell.
"""
__version__ = '0.1.0'
