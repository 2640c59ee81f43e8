#!/usr/bin/env python3
"""secure-init.py: the keys of docker/compose.secure.yaml, one volume per identity.

    secure-init.py --full DIR --out DIR --namespace NS --robots N --host H [--host H ...]
                   [--owner UID:GID]

--full DIR is a folder made by `zenform secure init` (the CA key included): when
it holds no manifest.json yet, it is made here, for NS, N robots and the hosts H
(the router's name as the other containers reach it: `router`). A folder that
exists already (a second `up`, or keys made on the host and bind-mounted there)
is kept, if it was made for NS, N and every H.

--out DIR holds one folder per identity (router, worldsim, leader, agent-0 ..
agent-<N-1>), each a named volume that only that identity's container mounts
(read-only, at /secure). Each is emptied and given what its process reads and
nothing else: manifest.json, ca/ca.crt, its own certs/<id>.crt, certs/<id>.key
and auth/<id>.password; the router also auth/credentials.txt and
access_control.json. The CA key stays in --full. The copies belong to --owner
(default 10001:10001, the image's user), keys and passwords chmod 600, folders
700: readable by the image's user, by nobody else.

Run as root (it reads keys of any owner and chowns); exits 0 when every
identity's folder is filled, 2 on a mismatch, with the reason.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from zenform.transport.security import ROUTER, SecureLayout, init_secure_dir

MANIFEST = "manifest.json"


def parse_owner(text: str) -> tuple[int, int]:
    uid, sep, gid = text.partition(":")
    if not (uid.isdigit() and sep and gid.isdigit()):
        raise argparse.ArgumentTypeError(f"{text!r}: expected UID:GID, e.g. 10001:10001")
    return int(uid), int(gid)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="secure-init.py", description=__doc__.splitlines()[0])
    p.add_argument("--full", type=Path, required=True, help="a `zenform secure init` folder")
    p.add_argument("--out", type=Path, required=True, help="one folder per identity in here")
    p.add_argument("--namespace", required=True, help="the run's namespace")
    p.add_argument("--robots", type=int, required=True, help="the run's number of robots")
    p.add_argument(
        "--host", dest="hosts", action="append", required=True, help="router name (repeatable)"
    )
    p.add_argument("--owner", type=parse_owner, default=(10001, 10001), help="UID:GID")
    return p


def check(layout: SecureLayout, ns: argparse.Namespace) -> list[str]:
    """Why the folder does not fit this compose file (empty if it does)."""
    wrong = []
    if layout.namespace != ns.namespace:
        wrong.append(f"namespace {layout.namespace}, expected {ns.namespace}")
    if layout.n_robots != ns.robots:
        wrong.append(f"{layout.n_robots} robots, expected {ns.robots}")
    missing = [h for h in ns.hosts if h not in layout.hosts]
    if missing:
        wrong.append(f"the router's certificate does not name {', '.join(missing)}")
    return wrong


def files_of(layout: SecureLayout, name: str) -> list[Path]:
    """What identity `name` reads, relative to the folder."""
    ident = layout.identity(name)
    paths = [layout.manifest, layout.ca_cert, ident.cert, ident.key, ident.password_file]
    if name == ROUTER:
        paths += [layout.credentials, layout.acl]
    return [p.relative_to(layout.root) for p in paths]


def fill(layout: SecureLayout, name: str, dst: Path, owner: tuple[int, int]) -> None:
    """Empty dst (a volume's root: kept itself) and copy in what `name` reads."""
    for child in dst.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()
    for rel in files_of(layout, name):
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(layout.root / rel, target)  # with its mode: 600 for keys and passwords
    for root, _dirs, files in os.walk(dst):
        os.chown(root, *owner)
        os.chmod(root, 0o700)
        for f in files:
            os.chown(os.path.join(root, f), *owner)


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    try:
        if not (ns.full / MANIFEST).exists():
            init_secure_dir(ns.full, ns.robots, ns.namespace, hosts=tuple(ns.hosts))
            print(f"secure-init: made {ns.full} for {ns.namespace}, {ns.robots} robots", flush=True)
        layout = SecureLayout.load(ns.full)
    except ValueError as exc:
        print(f"secure-init: {exc}", file=sys.stderr)
        return 2
    wrong = check(layout, ns)
    if wrong:
        print(
            f"secure-init: {ns.full} was made for another run: {'; '.join(wrong)}. "
            "Remove them (the volume: docker volume rm zenform-secure_secure) to have new "
            "ones made, or make them yourself: zenform secure init DIR --robots N "
            "--namespace NS --host router",
            file=sys.stderr,
        )
        return 2
    absent = [name for name in layout.identities if not (ns.out / name).is_dir()]
    if absent:
        print(
            f"secure-init: no volume for {', '.join(absent)} in {ns.out} "
            "(compose.secure.yaml mounts one per identity)",
            file=sys.stderr,
        )
        return 2
    for name in layout.identities:
        fill(layout, name, ns.out / name, ns.owner)
    uid, gid = ns.owner
    print(
        f"secure-init: {len(layout.identities)} identities of {layout.namespace}, "
        f"each in its own folder of {ns.out}, owned by {uid}:{gid}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
