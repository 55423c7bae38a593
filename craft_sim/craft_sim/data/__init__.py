"""Data: paired demonstrations generated, stored and read (``dataset.py``), rosbag2 bags
without rosbag2 (``bags.py``), what the bag recorder does without ROS (``recording.py``) and
recorded bags turned into training data (``bag_dataset.py``).

Imports the world and the one-shot task, never ``ros``.
"""
