"""The lab's administration commands: ``gplab certs``, ``gplab acl`` and the ``gplab router`` options.

Kept apart from :mod:`orchestrator.cli` (the daemon and the client commands); ``gplab`` registers them
with :func:`add_lab_commands` and dispatches to :func:`run_certs` / :func:`run_acl` (``gplab router``
runs in :func:`orchestrator.cli.run_router`, beside the daemon's serve loop). ``cryptography`` is
imported only when a command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from orchestrator.client.shell import ExitCode, Settings
from schemas import keys


def add_lab_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``certs``, ``acl`` and ``router``."""
    add_certs_command(sub)

    p = sub.add_parser("acl", help="write the bus's access control for the lab's routers (--acl of orchestrator "
                       "and router)")
    Settings.add_flags(p, "lab", help={"lab": None})
    p.add_argument("--certs", type=Path, default=None, metavar="DIR",
                   help="every identity certificate in DIR, each allowed what its role (OU) allows")
    p.add_argument("--username", action="append", default=[], metavar="NAME:ROLE",
                   help="also this usrpwd user, allowed what its role allows: worker, learner, user, router or "
                        "orchestrator (repeatable)")
    p.add_argument("--room", action="append", default=[], metavar="ROUTER=NAME[,NAME...]",
                   help="the worker, learner and user identities behind room router ROUTER: it may forward their "
                        "calls only (repeatable; a router without --room forwards for every worker and learner "
                        "and for no user)")
    p.add_argument("--no-trust-loopback", dest="trust_loopback", action="store_false",
                   help="do not allow everything to links on the loopback interface (local tools without "
                        "credentials); they then get what their identity's role allows")
    p.add_argument("--out", type=Path, default=None, help="write here (default: print)")

    p = sub.add_parser("router", help="run a plain Zenoh router between a room of workers and the orchestrator",
                       description="zenohd's role: routes a room of workers to the orchestrator, holds no state. "
                       "Listens on the --zenoh-config file's endpoints plus --listen, connects to its "
                       "connect/endpoints plus --connect (see deploy/README.md).")
    p.add_argument("--zenoh-config", default=None,
                   help="a Zenoh JSON5 config (TLS, auth), e.g. deploy/zenoh/lab-router.json5")
    p.add_argument("--listen", action="append", default=None,
                   help=f"endpoint to listen on, added to the config file's (default {keys.DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", default=None,
                   help="the orchestrator's endpoint (added to the config file's connect/endpoints)")
    p.add_argument("--insecure", action="store_true",
                   help="allow an endpoint beyond loopback that authenticates nobody (no client certificates, no "
                   "password), with a warning")
    p.add_argument("--acl", default=None, metavar="FILE",
                   help="the bus's access control (JSON from `gplab acl`): only the orchestrator serves orch/* "
                   "and publishes events, each worker leases only under its own identity, users never lease; "
                   "everything else is denied")


def add_certs_command(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``gplab certs init|issue|show``: the lab CA and one certificate per role and host (mutual TLS)."""
    from orchestrator.security import ROLES

    dir_help = "certificate directory (default $GPLAB_TLS_DIR, else /etc/gplab/tls)"
    p = sub.add_parser("certs", help="the lab CA and one TLS certificate per role and host",
                       description="Certificates for Zenoh's mutual TLS: `init` makes the lab CA, `issue` one "
                       "identity (subject CN = NAME, OU = role) signed by it, `show` what a certificate says.")
    csub = p.add_subparsers(dest="certs_cmd", required=True)
    c = csub.add_parser("init", help="create the lab CA (ca.pem 0644, ca-key.pem 0600)")
    c.add_argument("--dir", default=None, help=dir_help)
    Settings.add_flags(c, "lab", help={"lab": "lab name, recorded as O='gplab LAB' (default $GPLAB_LAB, else default)"})
    c.add_argument("--days", type=int, default=3650, help="validity of the CA in days (default 3650)")
    c.add_argument("--force", action="store_true", help="replace an existing CA (its certificates stop being trusted)")
    c = csub.add_parser("issue", help="issue NAME.pem (0644) and NAME-key.pem (0600), signed by the CA in --dir")
    c.add_argument("name", metavar="NAME", help="the identity: the certificate's CN and its file names")
    c.add_argument("--role", required=True, choices=ROLES,
                   help="its role, recorded as the subject's OU (access rules key on it)")
    c.add_argument("--dir", default=None, help=dir_help)
    c.add_argument("--host", dest="hosts", action="extend", nargs="+", default=[], metavar="HOSTNAME_OR_IP",
                   help="a DNS name or IP address peers dial (repeatable; default NAME, plus localhost and "
                   "127.0.0.1 for the orchestrator and router roles)")
    c.add_argument("--days", type=int, default=825, help="validity in days (default 825)")
    c.add_argument("--owner", default=None, metavar="USER[:GROUP]",
                   help="chown both files to the service's user (the key stays 0600)")
    c.add_argument("--force", action="store_true", help="replace an existing NAME.pem / NAME-key.pem")
    c = csub.add_parser("show", help="print a certificate's CN, role, issuer, SANs and expiry")
    c.add_argument("file", type=Path, metavar="FILE")


def run_acl(args: argparse.Namespace) -> int:
    """``gplab acl``: 0 when written, 2 when there is nothing to restrict or the certificates cannot be read."""
    from orchestrator.security.acl import lab_acl, lab_identities, parse_rooms

    try:
        cns = lab_identities(args.certs) if args.certs is not None else []
        acl = lab_acl(args.lab, cns, args.username, args.trust_loopback, parse_rooms(args.room))
        text = json.dumps(acl, indent=2) + "\n"
    except (ValueError, OSError) as e:
        print(f"gplab acl: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text)
        print(f"wrote {args.out}: {len(cns) + len(args.username)} identities, each allowed what its role allows and "
              "nobody else anything (workers and learners lease under their own name only, users submit and cancel "
              "under theirs, routers forward their rooms' calls only, nobody but the orchestrator serves orch/* "
              "or publishes events"
              + ("; loopback links are trusted)" if args.trust_loopback else ")"))
    return ExitCode.OK


def run_certs(args: argparse.Namespace) -> int:
    """``gplab certs``: 0 when done, 2 (with the reason on stderr) when refused or failed."""
    from orchestrator.security import certs

    d = Path(args.dir) if getattr(args, "dir", None) else certs.default_dir()
    try:
        if args.certs_cmd == "init":
            ca = certs.init_ca(d, args.lab, args.days, force=args.force)
            print(f"wrote {d / certs.CA_KEY} (CA key, 0600: keep it offline once the lab's certificates are issued)")
            print(f"wrote {ca} (CA certificate, 0644: copy it to every host of the lab)")
        elif args.certs_cmd == "issue":
            cert, key = certs.issue(d, args.name, args.role, args.hosts, args.days, args.owner, args.force)
            print(f"wrote {key} (private key, 0600)")
            print(f"wrote {cert} ({args.role} certificate, 0644)")
        else:
            for line in certs.describe(args.file.read_bytes()):
                print(line)
    except (ValueError, OSError) as e:
        print(f"gplab certs: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    return ExitCode.OK
