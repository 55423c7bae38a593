"""ROS 2 adapters for craft_sim (nodes wrapping the pure-Python simulator core): the nodes
(``sim_node.py``, ``reference_server.py``, ``recorder.py``), the system description
(``system.py``) and, in ``plumbing/``, what the nodes of both packages share.

Only this subpackage may import rclpy or *_msgs packages; the core in craft_sim/ must not.
"""
