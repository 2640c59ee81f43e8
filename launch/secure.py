"""`zenform secure`: create and inspect a run's security material.

    zenform secure init DIR --robots N --namespace NS [--host H ...] [--days D] [--force]
    zenform secure config DIR IDENTITY [--out FILE]

`init` writes the CA, one TLS key/cert and password per identity (router,
worldsim, leader, agent-0..agent-N-1), the router's usrpwd dictionary and its
access-control section (see zenform.transport.security). `config` prints (or writes,
chmod 600) one identity's Zenoh config as JSON: TLS, mTLS, user/password, the
size limits and, for "router", the dictionary and the access control; use it
with -c/--config together with a tls/ endpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from zenform.transport.security import (
    ROUTER,
    SecureLayout,
    init_secure_dir,
    nested_config,
    secure_overrides,
    write_private,
)


def add_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="secure_command", required=True, metavar="ACTION")
    init = sub.add_parser("init", help="create the CA, certificates, passwords and ACL of a run")
    init.add_argument("dir", type=Path, help="folder to create (chmod 700)")
    init.add_argument("--robots", type=int, required=True, metavar="N", help="number of agents")
    init.add_argument(
        "--namespace", required=True, metavar="NS", help="the run's key prefix, e.g. zenform/run42"
    )
    init.add_argument(
        "--host",
        dest="hosts",
        action="append",
        default=None,
        metavar="HOST",
        help="router host name or IP in the certificates (repeatable; "
        "default 127.0.0.1 and localhost)",
    )
    init.add_argument("--days", type=int, default=365, help="certificate validity (default 365)")
    init.add_argument(
        "--force", action="store_true", help="overwrite an initialised dir (all new keys)"
    )
    cfg = sub.add_parser("config", help="one identity's Zenoh config (JSON) from a secure dir")
    cfg.add_argument("dir", type=Path, help="a folder made by `zenform secure init`")
    cfg.add_argument("identity", help="router, worldsim, leader or agent-<i>")
    cfg.add_argument("--out", type=Path, default=None, help="write here (chmod 600), not stdout")


def _init(ns: argparse.Namespace) -> int:
    hosts = tuple(ns.hosts) if ns.hosts else ("127.0.0.1", "localhost")
    layout = init_secure_dir(
        ns.dir, ns.robots, ns.namespace, hosts=hosts, days=ns.days, overwrite=ns.force
    )
    print(f"secure dir {layout.root}: namespace {layout.namespace}, {layout.n_robots} robots")
    print(f"  CA          {layout.ca_cert}")
    print(f"  identities  {', '.join(layout.identities)}")
    print(f"  router      {layout.credentials.name}, {layout.acl.name}")
    print(f"  hosts       {', '.join(layout.hosts)} (connect with tls/<host>:<port>)")
    return 0


def _config(ns: argparse.Namespace) -> int:
    layout = SecureLayout.load(ns.dir)
    role = "router" if ns.identity == ROUTER else "client"
    conf = nested_config(secure_overrides(layout, ns.identity, role))
    conf["mode"] = role
    text = json.dumps(conf, indent=2) + "\n"
    if ns.out is None:
        sys.stdout.write(text)
    else:
        write_private(ns.out, text)
        print(f"wrote {ns.out} ({role} config of {ns.identity}, contains its password)")
    return 0


def main(ns: argparse.Namespace) -> int:
    try:
        if ns.secure_command == "init":
            return _init(ns)
        return _config(ns)
    except (ValueError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
