"""The learner: leases learn jobs and turns trial data into the next trials (step 5 of the loop).

* ``service``: the learner service (``__main__``: ``python -m workers.learner``, what ``gplab learner`` runs);
* ``damage_view``: what the learner draws of damage recovery (map_elites' map, ITE's adaptation) in Rerun;
* ``strategies``: one strategy per ``algorithm.kind``, where a learn job's spec meets the numerics.
"""
