"""The ROS plumbing that the nodes of both packages (craft_sim's and case_agent's) share:
parameters from config dataclasses (``params.py``), the one ``main()`` shape (``spin.py``),
service calls with deadlines (``calls.py``), messages <-> core types (``convert.py``), node
processes started with ``ros2 run`` (``processes.py``), the interface table of every topic
and service (``interface.py``), counters and ``/diagnostics`` (``diagnostics.py``),
per-step timestamps (``profile.py``), and which process published a message
(``participant.py``).

The nodes themselves live one level up (``craft_sim/ros/sim_node.py``,
``reference_server.py``, ``recorder.py``; ``case_agent/ros/``), beside the system
description ``system.py``.
"""
