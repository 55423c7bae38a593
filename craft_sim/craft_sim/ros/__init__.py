"""ROS 2 adapters for craft_sim (nodes wrapping the pure-Python simulator core).

Only this subpackage may import rclpy or *_msgs packages; the core in craft_sim/ must not.
"""
