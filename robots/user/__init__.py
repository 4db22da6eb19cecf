"""A lab's own robots: an MJCF file or a Gymnasium environment named in a spec, with its card as data.

Modules: :mod:`robots.user.cards` (the :class:`~schemas.robots.RobotCard` of an ``mjcf`` or ``gym`` config,
import-light: the standard library's XML parser checks the card's names against the model) and
:mod:`robots.user.task` (:class:`~robots.user.task.CardTask`: the card's start, saturating cost, success and
constraints in NumPy, the task half of both robots), :mod:`robots.user.gym_facts` (a Gymnasium environment's
facts read from it: what a ``gym`` card leaves out, and the refusals of an environment that cannot serve) and
:mod:`robots.user.gym` (:class:`~robots.user.gym.GymRobot`: the environment stepped as a lab robot).
"""
