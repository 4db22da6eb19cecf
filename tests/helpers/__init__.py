"""Functions and classes the tests share; test modules and conftest files import them from here, never from
each other (``tests/test_layout.py`` checks it). Conftest files hold fixtures only.

Modules, by topic:

* ``blueprint_check``: does every view of a Rerun blueprint show something on its timeline (``empty_views``).
* ``engine``: the engine on a real SQLite file driven by hand (``Clock``, ``open_engine``, ``tx``, the
  ``SIM``/``SIM2``/``LEARN`` workers, ``propose``, ``result``, GP-MPC model proposals with ``learn``).
* ``gym_envs``: small Gymnasium environments for the gym robot (``PointEnv``: NaN observations, unbounded
  actions, no control period, rgb frames; ``register_point``).
* ``ite_jobs``: hand-made ITE learn jobs on a 5 x 5 map of the biped's duty factors (``hand_map``, ``setup``,
  ``job``, ``ran``, ``gait``).
* ``map_elites_jobs``: hand-made map_elites learn jobs on a toy walker (``spec``, ``fake_sim``, ``run``, ``Store``,
  ``job``, ``loop``).
* ``mc``: Monte Carlo checks of the numerics (``sample``, ``assert_mean``, ``assert_cov``).
* ``mpc_models``: GP-MPC's shared test problems: a linear model with a known answer (``LIN``, ``WALL``,
  ``Upward``, ...) and random GP models over the NumPy pass's cases (``random_model``, ``random_setup``, ``CASES``).
* ``pilco_loop``: PILCO on real rollouts without the platform (``FakeData``, ``Loop``).
* ``ports``: a free loopback port (``free_port``).
* ``procs``: real orchestrator, worker and learner processes (``ProcGroup``, ``wait_ready``), the ``gplab``
  CLI as a child, and the checkout they run from (``ROOT``).
* ``rrd``: Rerun recordings read back (``read_rows``, ``scalars``, ``recording_ids``).
* ``specs``: the short cart-pole random-search spec most tests start from (``make_spec``).
* ``stub``: a scripted orchestrator on real Zenoh for the client tests (``Stub``) and the records it serves.
* ``tls``: certificates from ``gplab certs`` and shipped configs rewritten for a test (``make_certs``,
  ``templated``).
* ``trial_files``: real trial files from the real recorder (``rollout_file``, ``sized_file``, ``file_for``),
  poisoned ones (``poisoned``), ones rewritten with other times or metadata (``rewritten``) and as the recorder
  wrote them before wall-clock log times (``legacy``).
* ``toy_loop``: the strategies' in-memory trial loop on a toy objective (``Toy``, ``run_loop``, ``make_job``).

What the benchmarks share with the tests (the fuzzer, the network-namespace hosts and their link emulator)
lives in ``benchmarks/`` instead, since benchmarks import nothing from ``tests/``.
"""
