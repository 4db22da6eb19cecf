"""The PILCO cart-pole: MJCF model (:mod:`.model`), tasks (:mod:`.task`), robot (:mod:`.robot`)."""

from robots.cartpole.robot import CartPole

__all__ = ["CartPole"]
