"""The orchestrator: the daemon that schedules the lab, and the client layer everyone else imports.

Subpackages: ``client`` (what workers, learners, the CLI and users import), ``server`` (the daemon side,
imported only by the ``gplab`` entry point), ``telemetry`` (the Rerun layer the daemon, the workers and the CLI
import) and ``security`` (the lab CA, identities and the bus's access control). Modules:

* ``cli``: the ``gplab`` command line (``__main__``: ``python -m orchestrator`` runs it);
* ``launcher``: ``gplab up`` and ``gplab demo``, all processes on this machine;
* ``lab_commands``: the administration commands ``gplab certs``, ``gplab acl`` and the router's options;
* ``router``: ``gplab router``, a plain Zenoh router between a room of workers and the orchestrator.
"""
