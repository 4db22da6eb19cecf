"""Access control on the bus: with `gplab acl`, everything is denied but what each role allows; no identity but the
orchestrator serves orch/* or publishes events (a lease bound to its identity: see test_lease_identity.py)."""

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
    ANYTHING,
    ENDPOINTS_OUT,
    FOLLOW,
    FOLLOWED,
    LOOPBACK,
    SERVE,
    USER_READS,
    WORKER_READS,
    lab_acl,
    lab_identities,
    parse_rooms,
)
from schemas import keys
from schemas.endpoints import STATUS
from schemas.messages import StatusReply, StatusRequest
from tests.helpers.ports import free_port
from tests.helpers.procs import ROOT, ProcGroup

USERS = {"orchestrator": "o-secret", "rogue-worker": "r-secret", "alice": "a-secret"}


def test_the_section_denies_by_default_and_lists_every_identity(tmp_path: Path) -> None:
    acl = lab_acl("mylab", ["w1", "w2", "w1"], ["alice"])  # no roles: allowed nothing
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert acl["subjects"] == [{"id": LOOPBACK, "interfaces": ["lo"]},
                               {"id": "alice (usernames)", "usernames": ["alice"]},
                               {"id": "w1 (cert_common_names)", "cert_common_names": ["w1"]},
                               {"id": "w2 (cert_common_names)", "cert_common_names": ["w2"]}]
    assert acl["policies"] == [{"id": LOOPBACK, "subjects": [LOOPBACK], "rules": [ANYTHING]}]  # local tools only
    assert [p["id"] for p in lab_acl("mylab", ["w1"], trust_loopback=False)["policies"]] == []
    with pytest.raises(ValueError, match="no identity given"):
        lab_acl("mylab")
    d = tmp_path / "tls"
    certs.init_ca(d, "mylab")
    for name, role in (("orchestrator", "orchestrator"), ("room", "router"), ("w1", "worker"), ("bob", "user")):
        certs.issue(d, name, role)
    # every identity certificate (not the CA), with its role
    assert lab_identities(d) == {"bob": "user", "orchestrator": "orchestrator", "room": "router", "w1": "worker"}
    out = tmp_path / "acl.json"
    run = subprocess.run([sys.executable, "-m", "orchestrator", "acl", "--lab", "mylab", "--certs", str(d), "--out",
                          str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    written = json.loads(out.read_text())
    assert run.returncode == 0 and [s.get("cert_common_names") for s in written["subjects"]] == [
        None, ["bob"], ["orchestrator"], ["room"], ["w1"]]
    assert {p["id"] for p in written["policies"]} == {LOOPBACK, "bob (user)", "orchestrator (orchestrator)",
                                                      "room (router)", "w1 (worker)"}
    assert "4 identities" in run.stdout and "loopback links are trusted" in run.stdout
    roomed = subprocess.run([sys.executable, "-m", "orchestrator", "acl", "--lab", "mylab", "--certs", str(d),
                             "--room", "room=w1,bob"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    (calls,) = [r["key_exprs"] for r in json.loads(roomed.stdout)["rules"] if r["id"] == "room calls for its room"]
    assert roomed.returncode == 0 and {"gplab/mylab/orch/submit/bob", "gplab/mylab/orch/lease/w1"} <= set(calls)
    bad = subprocess.run([sys.executable, "-m", "orchestrator", "acl", "--certs", str(d), "--room", "w1=bob"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "room 'w1': 'w1' is not a router identity" in bad.stderr
    empty = subprocess.run([sys.executable, "-m", "orchestrator", "acl"], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
    assert empty.returncode == 2 and "no identity given" in empty.stderr


def test_each_role_is_allowed_its_own_calls_only() -> None:
    acl = lab_acl("mylab", {"w1": "worker", "room": "router", "orch": "orchestrator"},
                  ["w2:worker", "l1:learner", "alice:user", "w1"])
    rules = {r["id"]: r for r in acl["rules"]}
    policies = {p["id"]: (p["subjects"], p["rules"]) for p in acl["policies"]}
    assert policies["w1 (worker)"] == (["w1 (cert_common_names)", "w1 (usernames)"],
                                       ["w1 calls", "w1 hears its replies", "w1 is present"])
    lease_keys = {f"gplab/mylab/orch/{ep}/w1" for ep in ("lease", "renew", "complete")}
    assert set(rules["w1 calls"]["key_exprs"]) == lease_keys | {f"gplab/mylab/orch/{ep}" for ep in WORKER_READS}
    assert (rules["w1 calls"]["flows"], rules["w1 calls"]["messages"]) == (["ingress"], ["query"])
    assert rules["w1 hears its replies"]["key_exprs"] == rules["w1 calls"]["key_exprs"]
    heard = rules["w1 hears its replies"]
    assert (heard["flows"], heard["messages"]) == (["egress"], ["reply"])
    assert rules["w1 is present"]["key_exprs"] == ["gplab/mylab/alive/w1/**"]
    assert policies["l1 (learner)"][1] == ["l1 calls", "l1 hears its replies", "l1 is present"]
    assert policies["alice (user)"][1] == ["alice calls", "alice hears its replies", FOLLOW, FOLLOWED]
    assert set(rules["alice calls"]["key_exprs"]) == {f"gplab/mylab/orch/{ep}/alice" for ep in ("submit", "cancel")} | {
        f"gplab/mylab/orch/{ep}" for ep in USER_READS}
    assert rules[FOLLOW]["messages"] == ["declare_subscriber"] and rules[FOLLOWED]["messages"] == ["put"]
    # a router without a room forwards for every worker and learner, no user; it serves nothing
    assert policies["room (router)"][1] == [SERVE, ENDPOINTS_OUT, "room calls for its room",
                                            "room hears its room's replies", "room forwards its room's presence"]
    assert set(rules["room calls for its room"]["key_exprs"]) == {
        f"gplab/mylab/orch/{ep}/{n}" for ep in ("lease", "renew", "complete") for n in ("l1", "w1", "w2")} | {
        f"gplab/mylab/orch/{ep}" for ep in WORKER_READS}
    assert rules["room hears its room's replies"]["key_exprs"] == rules["room calls for its room"]["key_exprs"]
    assert rules["room forwards its room's presence"]["key_exprs"] == [f"gplab/mylab/alive/{n}/**"
                                                                       for n in ("l1", "w1", "w2")]
    assert (rules[SERVE]["permission"], rules[SERVE]["flows"], rules[SERVE]["key_exprs"]) == (
        "deny", ["ingress"], ["gplab/mylab/**"])
    assert set(rules[SERVE]["messages"]) == {"declare_queryable", "reply", "put", "delete"}
    assert (rules[ENDPOINTS_OUT]["flows"], rules[ENDPOINTS_OUT]["messages"], rules[ENDPOINTS_OUT]["key_exprs"]) == (
        ["egress"], ["declare_queryable"], ["gplab/mylab/orch/**"])
    assert policies["orch (orchestrator)"][1] == [ANYTHING]
    assert rules[ANYTHING]["key_exprs"] == ["gplab/mylab/**"] and rules[ANYTHING]["flows"] == ["ingress", "egress"]
    assert all(r["permission"] == "allow" for r in acl["rules"] if r["id"] != SERVE)
    assert not any(k.endswith("/w2") or "/alive/w2/" in k for p in ("w1 calls", "w1 is present")
                   for k in rules[p]["key_exprs"])
    for bad, why in ((["w1:boss"], "unknown role 'boss'"), (["anonymous"], "callers without credentials"),
                     (["bad name"], "bad user name"), (["w1:worker", "w1:user"], "given two roles")):
        with pytest.raises(ValueError, match=why):
            lab_acl("mylab", usernames=bad)
    with pytest.raises(ValueError, match="'w1' is a worker certificate and a user user: give it one role"):
        lab_acl("mylab", {"w1": "worker"}, ["w1:user"])


def test_a_room_router_forwards_for_the_identities_of_its_room_only() -> None:
    ids = {"r1": "router", "r2": "router", "r3": "router", "w1": "worker", "w2": "worker", "l1": "learner",
           "alice": "user", "bob": "user", "orch": "orchestrator"}
    acl = lab_acl("mylab", ids, rooms=parse_rooms(["r1=w1,alice", "r1=l1", "r2=w2"]))
    rules = {r["id"]: r for r in acl["rules"]}
    policies = {p["id"]: p["rules"] for p in acl["policies"]}
    assert set(rules["r1 calls for its room"]["key_exprs"]) == {
        *(f"gplab/mylab/orch/{ep}/{n}" for ep in ("lease", "renew", "complete") for n in ("l1", "w1")),
        "gplab/mylab/orch/submit/alice", "gplab/mylab/orch/cancel/alice",
        *(f"gplab/mylab/orch/{ep}" for ep in USER_READS)}  # USER_READS holds WORKER_READS
    assert rules["r1 forwards its room's presence"]["key_exprs"] == ["gplab/mylab/alive/l1/**",
                                                                     "gplab/mylab/alive/w1/**"]
    assert policies["r1 (router)"][-2:] == [FOLLOW, FOLLOWED]  # a user in its room follows events through it
    assert set(rules["r2 calls for its room"]["key_exprs"]) == {
        *(f"gplab/mylab/orch/{ep}/w2" for ep in ("lease", "renew", "complete")),
        *(f"gplab/mylab/orch/{ep}" for ep in WORKER_READS)}
    assert FOLLOW not in policies["r2 (router)"]
    everyone_s = {k for r in ("r1", "r2", "r3") for k in rules[f"{r} calls for its room"]["key_exprs"]}
    assert not any(k.endswith("/bob") for k in everyone_s)  # nobody named bob: no router submits as him
    assert not any(k.endswith("/alice") for k in rules["r3 calls for its room"]["key_exprs"])  # the default: no user
    only = lab_acl("mylab", {"r1": "router", "alice": "user"}, rooms={})
    assert [p["rules"] for p in only["policies"] if p["id"] == "r1 (router)"] == [[SERVE, ENDPOINTS_OUT]]
    for rooms, why in (({"w1": ["w2"]}, r"'w1' is not a router identity of the lab \(its role: worker\)"),
                       ({"nobody": ["w2"]}, r"not a router identity of the lab \(its role: not listed\)"),
                       ({"r1": ["r2"]}, r"'r2' is not a worker, learner or user identity of the lab \(its role: "
                        r"router\)"),
                       ({"r1": ["orch"]}, "its role: orchestrator"), ({"r1": ["w9"]}, "its role: not listed")):
        with pytest.raises(ValueError, match=why):
            lab_acl("mylab", ids, rooms=rooms)
    for bad in ("r1", "r1=", "=w1", "r1=,"):
        with pytest.raises(ValueError, match="expected ROUTER=NAME"):
            parse_rooms([bad])
    assert parse_rooms(["r1=w1, w2", "r1=w2,l1"]) == {"r1": ["w1", "w2", "l1"]}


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
    acl.write_text(json.dumps(lab_acl(keys.DEFAULT_LAB, usernames=["rogue-worker:worker", "alice:user"],
                                      trust_loopback=False)))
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
