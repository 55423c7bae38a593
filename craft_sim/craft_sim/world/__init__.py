"""The world (spec Part 1): the rules as data (``rules.py`` + ``rules.yaml``), task lists and
their success (``tasks.py``), the state and its transition (``world.py``), the observation
(``render.py``; ``decode.py`` its exact inverse; ``affordance.py`` the actions that change
nothing; ``human_view.py`` a picture for people), the gymnasium env (``env.py``, an episode
start drawn by ``reset.py``) and its batched numpy twin (``vec_env.py``).

Imports nothing of ``oneshot``, ``data`` or ``ros``: the layers above it build on it.
"""
