"""The sim worker: leases rollout jobs for its robot and runs them in MuJoCo (steps 3-4 of the loop).

* ``service``: the sim worker process (``__main__``: ``python -m workers.sim``, what ``gplab worker`` runs);
* ``options``: which robot a worker serves (``--robot NAME``, ``gym:ENV_ID``, ``--robot-card FILE``) and its
  pre-flight;
* ``rollout``: one trial on a simulated robot;
* ``policies``: the policies a worker executes, built from a trial's policy spec;
* ``gait``: policy kind ``gait``, the biped's finite-state-machine gait controller;
* ``gpmpc``: policy kind ``gpmpc``, GP-MPC planning at every control step.
"""
