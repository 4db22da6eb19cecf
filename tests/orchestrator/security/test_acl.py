"""Access control on the bus: with `gplab acl`, no identity but the orchestrator serves orch/* or publishes events."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from orchestrator.client.bus import call, client_config
from orchestrator.security import certs
from orchestrator.security.acl import NOT_ORCHESTRATOR, lab_acl, lab_identities
from schemas import keys
from schemas.endpoints import STATUS
from schemas.messages import StatusReply, StatusRequest
from tests.conftest import free_port
from tests.procs import ROOT, ProcGroup

USERS = {"orchestrator": "o-secret", "rogue-worker": "r-secret", "alice": "a-secret"}


def test_the_section_restricts_every_listed_identity(tmp_path: Path) -> None:
    acl = lab_acl("mylab", ["w1", "w2", "w1"], ["alice"])
    assert acl["enabled"] and acl["default_permission"] == "allow"
    (subject,) = acl["subjects"]
    assert subject == {"id": NOT_ORCHESTRATOR, "cert_common_names": ["w1", "w2"], "usernames": ["alice"]}
    keys_denied = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert keys_denied == {"gplab/mylab/orch/**", "gplab/mylab/events/**"}
    assert all(r["permission"] == "deny" and r["flows"] == ["ingress"] for r in acl["rules"])
    with pytest.raises(ValueError, match="no identity to restrict"):
        lab_acl("mylab")
    d = tmp_path / "tls"
    certs.init_ca(d, "mylab")
    for name, role in (("orchestrator", "orchestrator"), ("room", "router"), ("w1", "worker"), ("bob", "user")):
        certs.issue(d, name, role)
    assert lab_identities(d) == ["bob", "room", "w1"]  # every identity but the orchestrator's (and not the CA)
    out = tmp_path / "acl.json"
    run = subprocess.run([sys.executable, "-m", "orchestrator", "acl", "--lab", "mylab", "--certs", str(d), "--out",
                          str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    (subject,) = json.loads(out.read_text())["subjects"]
    assert run.returncode == 0 and subject["cert_common_names"] == ["bob", "room", "w1"]
    empty = subprocess.run([sys.executable, "-m", "orchestrator", "acl"], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
    assert empty.returncode == 2 and "no identity to restrict" in empty.stderr


def session(endpoint: str, user: str) -> zenoh.Session:
    conf = client_config([endpoint])
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": USERS[user]}))
    return zenoh.open(conf)


@pytest.fixture(params=[True, False], ids=["with-acl", "without-acl"])
def lab(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, bool]]:
    (tmp_path / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    conf = tmp_path / "orch.json5"
    conf.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "orchestrator", "password": USERS["orchestrator"], "dictionary_file": str(tmp_path / "users.txt")}}}}))
    acl = tmp_path / "acl.json"
    acl.write_text(json.dumps(lab_acl(keys.DEFAULT_LAB, usernames=["rogue-worker", "alice"])))
    plain = f"tcp/127.0.0.1:{free_port()}"
    g = ProcGroup(tmp_path / "logs")
    g.spawn("orch", "orchestrator", "orchestrator", "--zenoh-config", str(conf), "--listen", plain, "--data-dir",
            str(tmp_path / "data"), "--no-rerun", *(["--acl", str(acl)] if request.param else []))
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                s = session(plain, "alice")
                break
            except zenoh.ZError:
                assert time.monotonic() < deadline, g.logs()
                time.sleep(0.2)
        s.close()
        yield plain, request.param
    finally:
        g.close()


@pytest.mark.integration
def test_a_forged_queryable_and_forged_events(lab: tuple[str, bool]) -> None:
    endpoint, acl = lab
    rogue, alice = session(endpoint, "rogue-worker"), session(endpoint, "alice")
    try:
        heard: list[str] = []
        q = rogue.declare_queryable(f"{keys.root(keys.DEFAULT_LAB)}/orch/**",
                                    lambda query: heard.append(str(query.key_expr)))  # never replies
        events: list[bytes] = []
        sub = alice.declare_subscriber(keys.events_all(keys.DEFAULT_LAB), lambda s: events.append(s.payload.to_bytes()))
        time.sleep(0.5)
        rogue.put(keys.events(keys.DEFAULT_LAB, "forged"), b'{"kind": "trial_done"}')
        t0 = time.monotonic()
        reply = call(alice, keys.DEFAULT_LAB, STATUS, StatusRequest(), timeout=3)
        took = time.monotonic() - t0
        time.sleep(0.3)
        assert isinstance(reply, StatusReply)
        if acl:  # the forged queryable hears nothing, delays nothing; the forged event reaches nobody
            assert heard == [] and events == [] and took < 1.0
        else:  # the attack is real: the rogue receives the user's request (and the call waits for it)
            assert heard and events
        q.undeclare()
        sub.undeclare()
    finally:
        rogue.close()
        alice.close()
