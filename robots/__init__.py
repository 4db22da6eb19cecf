"""Robots: MuJoCo models and task logic, one folder per robot (the physics side of a rollout).

A sim worker builds a robot with :func:`robots.registry.make_robot` from the ``robot`` and ``task``
configs of a rollout job, then drives it with ``reset`` / ``step``. This package imports only
:mod:`schemas` (plus MuJoCo and NumPy).
"""
