"""Access control on the bus: with `gplab acl`, no identity but the orchestrator serves orch/* or publishes events,
and each role calls only its endpoints (a lease bound to its identity: see test_lease_identity.py)."""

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
from orchestrator.security.acl import (
    EVENTS,
    NO_PRESENCE,
    NO_RUNS,
    NO_WORK,
    READ_ENDPOINTS,
    SERVE,
    lab_acl,
    lab_identities,
)
from schemas import keys
from schemas.endpoints import STATUS
from schemas.messages import StatusReply, StatusRequest
from tests.conftest import free_port
from tests.procs import ROOT, ProcGroup

USERS = {"orchestrator": "o-secret", "rogue-worker": "r-secret", "alice": "a-secret"}


def test_the_section_restricts_every_listed_identity(tmp_path: Path) -> None:
    acl = lab_acl("mylab", ["w1", "w2", "w1"], ["alice"])  # no roles: the two rules of everyone
    assert acl["enabled"] and acl["default_permission"] == "allow"
    assert acl["subjects"] == [{"id": "alice (usernames)", "usernames": ["alice"]},
                               {"id": "w1 (cert_common_names)", "cert_common_names": ["w1"]},
                               {"id": "w2 (cert_common_names)", "cert_common_names": ["w2"]}]
    assert {p["id"]: p["rules"] for p in acl["policies"]} == {f"{n} (no role)": [SERVE, EVENTS]
                                                              for n in ("alice", "w1", "w2")}
    keys_denied = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert keys_denied == {"gplab/mylab/orch/**", "gplab/mylab/events/**"}
    assert all(r["permission"] == "deny" and r["flows"] == ["ingress"] for r in acl["rules"])
    with pytest.raises(ValueError, match="no identity to restrict"):
        lab_acl("mylab")
    d = tmp_path / "tls"
    certs.init_ca(d, "mylab")
    for name, role in (("orchestrator", "orchestrator"), ("room", "router"), ("w1", "worker"), ("bob", "user")):
        certs.issue(d, name, role)
    # every identity but the orchestrator's (and not the CA), with its role
    assert lab_identities(d) == {"bob": "user", "room": "router", "w1": "worker"}
    out = tmp_path / "acl.json"
    run = subprocess.run([sys.executable, "-m", "orchestrator", "acl", "--lab", "mylab", "--certs", str(d), "--out",
                          str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    written = json.loads(out.read_text())
    assert run.returncode == 0 and [s["cert_common_names"] for s in written["subjects"]] == [["bob"], ["room"], ["w1"]]
    assert {p["id"] for p in written["policies"]} == {"bob (user)", "room (router)", "w1 (worker)"}
    empty = subprocess.run([sys.executable, "-m", "orchestrator", "acl"], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
    assert empty.returncode == 2 and "no identity to restrict" in empty.stderr


def test_each_role_may_call_only_its_endpoints_and_a_worker_only_its_own_lease_keys() -> None:
    acl = lab_acl("mylab", {"w1": "worker", "room": "router"}, ["w2:worker", "l1:learner", "alice:user", "w1"])
    rules = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    policies = {p["id"]: (p["subjects"], p["rules"]) for p in acl["policies"]}
    assert policies["w1 (worker)"] == (["w1 (cert_common_names)", "w1 (usernames)"],
                                       [SERVE, EVENTS, NO_RUNS, "the leases of others than w1",
                                        "the presence of others than w1"])
    assert policies["alice (user)"] == (["alice (usernames)"], [SERVE, EVENTS, NO_WORK,
                                                                "the experiments of others than alice", NO_PRESENCE])
    assert policies["room (router)"][1] == [SERVE, EVENTS]  # a router forwards its room's requests
    unnamed = {f"gplab/mylab/orch/{ep}{tail}" for tail in ("", "/anonymous") for ep in keys.BOUND_ENDPOINTS}
    assert set(rules[NO_WORK]) == {f"gplab/mylab/orch/{ep}/**" for ep in ("lease", "renew", "complete")} | {
        k for k in unnamed if "/submit" in k or "/cancel" in k}  # ** covers the bare keys too
    assert set(rules[NO_RUNS]) == {f"gplab/mylab/orch/{ep}" for ep in READ_ENDPOINTS} | {
        "gplab/mylab/orch/submit/**", "gplab/mylab/orch/cancel/**"} | {
        k for k in unnamed if "/submit" not in k and "/cancel" not in k}
    assert set(rules["the experiments of others than alice"]) == {
        f"gplab/mylab/orch/{ep}/{who}" for ep in ("submit", "cancel") for who in ("l1", "room", "w1", "w2")}
    assert set(rules["the presence of others than w1"]) == {
        f"gplab/mylab/alive/{who}/**" for who in ("anonymous", "alice", "l1", "room", "w2")}
    assert rules[NO_PRESENCE] == ["gplab/mylab/alive/**"]
    theirs = set(rules["the leases of others than w1"])
    assert "gplab/mylab/orch/complete/w2" in theirs and "gplab/mylab/orch/lease/l1" in theirs
    assert not any(k.endswith("/w1") for k in theirs) and len(theirs) == 3 * 4  # alice, l1, room, w2
    for bad, why in ((["w1:boss"], "unknown role 'boss'"), (["anonymous"], "callers without credentials"),
                     (["o:orchestrator"], "the orchestrator is not restricted"), (["bad name"], "bad user name"),
                     (["w1:worker", "w1:user"], "given two roles")):
        with pytest.raises(ValueError, match=why):
            lab_acl("mylab", usernames=bad)
    with pytest.raises(ValueError, match="'w1' is a worker certificate and a user user: give it one role"):
        lab_acl("mylab", {"w1": "worker"}, ["w1:user"])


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
