"""The lab's identities: one certificate per role and host, signed by the lab CA (:mod:`.certs`).

* :mod:`~orchestrator.security.certs`: ``gplab certs``, the lab CA and the per-role certificates;
* :mod:`~orchestrator.security.identities`: what a certificate says and whether to trust it;
* :mod:`~orchestrator.security.acl`: the bus's access control per identity and role (``gplab acl``).

This module stays import-light (no ``cryptography``) so the ``gplab`` parser can list the roles
without loading the X.509 machinery; :mod:`orchestrator.security.certs` holds the tool itself.
"""

from __future__ import annotations

#: The roles a lab certificate can carry (its subject's OU), the key of later access rules.
ROLES: tuple[str, ...] = ("orchestrator", "router", "worker", "learner", "user")

__all__ = ["ROLES"]
