"""A lab's own robots: an MJCF file or a Gymnasium environment named in a spec, with its card as data.

Modules: :mod:`robots.user.cards` (the :class:`~schemas.robots.RobotCard` of an ``mjcf`` or ``gym`` config,
import-light: the standard library's XML parser checks the card's names against the model) and
:mod:`robots.user.task` (:class:`~robots.user.task.CardTask`: the card's start, saturating cost, success and
constraints in NumPy, the task half of both robots), :mod:`robots.user.gym_facts` (a Gymnasium environment's
facts read from it: what a ``gym`` card leaves out, and the refusals of an environment that cannot serve),
:mod:`robots.user.gym` (:class:`~robots.user.gym.GymRobot`: the environment stepped as a lab robot),
:mod:`robots.user.mjcf` (:class:`~robots.user.mjcf.MjcfRobot`: the MJCF text compiled by MuJoCo, the card's joints
and actuators checked and mapped by name), :mod:`robots.user.loading` (import-light: a spec's ``robot.model`` file
read into ``robot.xml`` before the spec is sent, one completion step per robot, the pre-flight build) and
:mod:`robots.user.preflight` (``python -m robots.user.preflight``: the child process that builds a spec's robots
where MuJoCo lives, so the SDK refuses a model that does not compile).
"""
