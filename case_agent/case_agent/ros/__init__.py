"""ROS 2 adapters for case_agent (nodes wrapping the pure-Python agent core).

Only this subpackage may import rclpy or *_msgs packages; the core in case_agent/ must not.
"""
