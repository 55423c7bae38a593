"""CASE imitation-learning agent for Craft World.

The pure-Python core lives in this package and must import without ROS; the ROS 2 nodes
live in case_agent.ros.
"""
