"""Secure deployment material for a zenform run: TLS/mTLS, user/password, ACL.

Pure file generation and config building: no sockets, no zenoh import (the
overrides are plain config-path -> JSON-value maps for
`zenform.transport.zenoh_bus.make_config(extra=...)`).

`init_secure_dir(dir, n_robots, namespace)` writes::

    DIR/                      (chmod 700)
      manifest.json           what is where (paths relative to DIR)
      ca/ca.crt  ca/ca.key    the run's own certificate authority
      certs/<id>.crt <id>.key one TLS identity per process, CN = <id>; only the
                              router's may serve (serverAuth, the hosts as
                              names), the others are client-only (clientAuth)
      auth/credentials.txt    the router's usrpwd dictionary, "user:password" lines
      auth/<id>.password      each identity's own password
      access_control.json     the router's `access_control` config section

with identities ``router``, ``worldsim``, ``leader`` and ``agent-0`` ..
``agent-<n-1>``.  Every private key and password file is chmod 600.

`secure_overrides(layout_or_dir, identity, role)` gives the config overrides of
one process: TLS only (``transport/link/protocols = ["tls"]``), mTLS with the
run's CA, its certificate, its usrpwd user/password, shared memory off and
``transport/link/rx/max_message_size`` = MAX_PAYLOAD + 4 KiB; for the router
also its listening certificate, the usrpwd dictionary, the access-control
section and a low-pass filter dropping payloads over wire.MAX_PAYLOAD.

Access control (enforced by the router; every process must be a CLIENT of it,
multicast scouting off, so all traffic crosses the router):

* default deny; each identity is a subject bound to BOTH its certificate's
  common name and its usrpwd username (a cert of one identity with the
  password of another matches no subject, so it may do nothing);
* data (put, query, reply) and declarations made BY an identity are checked
  on ingress, data delivered TO it on egress, key by key (see `grants`):
  agent i may put only robot/i/{pose,cmd,telemetry} and hold only the token
  robot/i/alive; worldsim only world/* keys and robot/*/odom; leader only
  leader/*;
* subscriber and queryable declarations of the run's namespace are forwarded
  to every identity of the run (egress, ``<ns>/**``), so publishers' and
  queriers' matching status works; this discloses who listens where within
  the run, never any data. Liveliness tokens reach only their watchers.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import re
import secrets
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from zenform.transport.wire import MAX_PAYLOAD, MAX_ROBOT_ID, Keys

FORMAT = "zenform-secure/1"
MANIFEST = "manifest.json"
# Size limits. The router's low-pass filter drops any put/delete/query/reply
# whose payload + attachment exceeds MAX_PAYLOAD (exactly the wire limit);
# transport/link/rx/max_message_size bounds every reassembled network message
# (payload + key + headers) on every process, hence a little slack.
MAX_MESSAGE_SIZE = MAX_PAYLOAD + 4096  # bytes
CERT_DAYS = 365
ROUTER, WORLDSIM, LEADER = "router", "worldsim", "leader"
ROLES = ("router", "client")

# message kinds of the access_control rules (zenoh 1.x)
PUT, DELETE = "put", "delete"
DECLARE_SUBSCRIBER, QUERY = "declare_subscriber", "query"
DECLARE_QUERYABLE, REPLY = "declare_queryable", "reply"
LIVELINESS_TOKEN = "liveliness_token"
DECLARE_LIVELINESS_SUBSCRIBER = "declare_liveliness_subscriber"
LIVELINESS_QUERY = "liveliness_query"
# declarations forwarded to every identity of the run, so that publishers and
# queriers see their matching status (liveliness tokens only to watchers)
_DISCOVERY = (DECLARE_SUBSCRIBER, DECLARE_QUERYABLE)

_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOSTNAME = re.compile(rf"(?=.{{1,253}}$){_LABEL}(?:\.{_LABEL})*")


def agent_identity(i: int) -> str:
    return f"agent-{i}"


# ------------------------------------------------------------------ grants


@dataclass(frozen=True)
class Grants:
    """What one identity does on the bus (full key expressions)."""

    put: tuple[str, ...] = ()  # keys it publishes
    subscribe: tuple[str, ...] = ()  # key exprs it subscribes to
    query: tuple[str, ...] = ()  # key exprs it queries
    queryable: tuple[str, ...] = ()  # queryables it declares (and replies on)
    token: tuple[str, ...] = ()  # liveliness tokens it declares
    watch: tuple[str, ...] = ()  # liveliness key exprs it watches


def grants(namespace: str, n_robots: int) -> dict[str, Grants]:
    """Identity -> Grants of a run: the flows of agent, worldsim and leader."""
    k = Keys(namespace)
    _check_robots(n_robots)
    out: dict[str, Grants] = {
        ROUTER: Grants(),  # the router's own session is not a transport face
        WORLDSIM: Grants(
            put=(k.all_odom(), k.clock(), k.control(), k.status()),
            subscribe=(k.all_cmds(), k.all_telemetry(), k.leader(), k.control()),
            queryable=(k.obstacles(), k.slots(), k.run_state(), k.time()),
            token=(k.world_alive(),),
            watch=(k.all_alive(), k.leader_alive()),
        ),
        LEADER: Grants(
            put=(k.leader(),),
            subscribe=(k.clock(), k.control()),
            query=(k.run_state(), k.time()),
            token=(k.leader_alive(),),
        ),
    }
    for i in range(n_robots):
        out[agent_identity(i)] = Grants(
            put=(k.pose(i), k.cell_poses_of(i), k.cmd(i), k.telemetry(i)),
            subscribe=(k.odom(i), k.all_poses(), k.leader(), k.control()),
            query=(k.obstacles(), k.slots(), k.run_state(), k.time()),
            token=(k.alive(i),),
            watch=(k.all_alive(),),
        )
    return out


def _rule(rid: str, flow: str, messages: Iterable[str], keys: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": sorted(set(keys)),
    }


def access_control(namespace: str, n_robots: int) -> dict[str, Any]:
    """The router's `access_control` section: default deny, one subject per
    identity (cert common name AND username), allow rules from `grants`."""
    Keys(namespace)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for ident, g in grants(namespace, n_robots).items():
        if ident == ROUTER:
            continue
        # (flow, what, messages, keys): ingress = sent by ident, egress = sent to ident
        wanted = (
            ("ingress", "put", (PUT,), g.put),
            ("ingress", "subscribe", (DECLARE_SUBSCRIBER,), g.subscribe),
            ("ingress", "query", (QUERY,), g.query),
            ("ingress", "queryable", (DECLARE_QUERYABLE, REPLY), g.queryable),
            ("ingress", "token", (LIVELINESS_TOKEN,), g.token),
            ("ingress", "watch", (DECLARE_LIVELINESS_SUBSCRIBER, LIVELINESS_QUERY), g.watch),
            ("egress", "data", (PUT,), g.subscribe),
            ("egress", "queries", (QUERY,), g.queryable),
            ("egress", "replies", (REPLY,), g.query),
            ("egress", "tokens", (LIVELINESS_TOKEN,), g.watch),
            ("egress", "discovery", _DISCOVERY, (f"{namespace}/**",)),
        )
        ids = []
        for flow, what, messages, keys in wanted:
            if keys:
                rid = f"{ident}/{flow}/{what}"
                rules.append(_rule(rid, flow, messages, keys))
                ids.append(rid)
        subjects.append({"id": ident, "cert_common_names": [ident], "usernames": [ident]})
        policies.append({"id": ident, "rules": ids, "subjects": [ident]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ------------------------------------------------------------------ layout


@dataclass(frozen=True)
class Identity:
    name: str  # = TLS common name = usrpwd user
    role: str  # router | worldsim | leader | agent
    robot: int | None
    cert: Path
    key: Path
    password_file: Path

    def password(self) -> str:
        return self.password_file.read_text(encoding="utf-8").strip()


@dataclass(frozen=True)
class SecureLayout:
    """Where the files of a secure dir are (absolute paths)."""

    root: Path
    namespace: str
    n_robots: int
    hosts: tuple[str, ...]
    ca_cert: Path
    ca_key: Path
    credentials: Path
    acl: Path
    manifest: Path
    max_message_size: int
    max_payload: int
    identities: Mapping[str, Identity] = field(default_factory=dict)

    def identity(self, name: str) -> Identity:
        try:
            return self.identities[name]
        except KeyError:
            raise ValueError(
                f"identity = {name!r}: not in {self.root} (known: {', '.join(self.identities)})"
            ) from None

    def access_control(self) -> dict[str, Any]:
        return json.loads(self.acl.read_text(encoding="utf-8"))

    @classmethod
    def load(cls, root: str | Path) -> SecureLayout:
        """The layout described by root/manifest.json."""
        root = Path(root).resolve()
        path = root / MANIFEST
        try:
            m = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ValueError(
                f"{path}: no manifest (create it with `zenform secure init`)"
            ) from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e})") from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            fmt = m.get("format") if isinstance(m, dict) else None
            raise ValueError(f"{path}: format = {fmt!r}: expected {FORMAT!r}")
        try:
            return cls(
                root=root,
                namespace=m["namespace"],
                n_robots=int(m["n_robots"]),
                hosts=tuple(m["hosts"]),
                ca_cert=root / m["ca"]["cert"],
                ca_key=root / m["ca"]["key"],
                credentials=root / m["router"]["credentials"],
                acl=root / m["router"]["access_control"],
                manifest=path,
                max_message_size=int(m["max_message_size"]),
                max_payload=int(m["max_payload"]),
                identities={
                    name: Identity(
                        name=name,
                        role=d["role"],
                        robot=d["robot"],
                        cert=root / d["cert"],
                        key=root / d["key"],
                        password_file=root / d["password_file"],
                    )
                    for name, d in m["identities"].items()
                },
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: malformed manifest ({type(e).__name__}: {e})") from None


# ------------------------------------------------------------------ validation


def _check_robots(n_robots: Any) -> int:
    if (
        isinstance(n_robots, bool)
        or not isinstance(n_robots, int)
        or not 1 <= n_robots <= MAX_ROBOT_ID + 1
    ):
        raise ValueError(f"n_robots = {n_robots!r}: expected an integer in 1..{MAX_ROBOT_ID + 1}")
    return n_robots


def _check_hosts(hosts: Any) -> tuple[str, ...]:
    if isinstance(hosts, str) or not isinstance(hosts, Iterable):
        raise ValueError(f"hosts = {hosts!r}: expected a sequence of host names / IP addresses")
    out = tuple(hosts)
    if not out:
        raise ValueError("hosts = (): expected at least one host name or IP address")
    for h in out:
        if not isinstance(h, str):
            raise ValueError(f"host = {h!r}: expected a string")
        try:
            ipaddress.ip_address(h)
        except ValueError:
            if not _HOSTNAME.fullmatch(h):
                raise ValueError(f"host = {h!r}: not an IP address or DNS name") from None
    return out


# ------------------------------------------------------------------ files


def _write(path: Path, data: bytes | str, mode: int = 0o644) -> None:
    """Write path atomically (temp file in the same dir, fsync, rename), chmod mode."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _pem_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _pem_cert(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _cert_builder(subject: str, issuer: Any, key: Any, days: int, ca: bool) -> Any:
    """An X.509 builder for `key` with what a CA and a leaf share: subject,
    issuer, validity (from 5 minutes ago, clocks differ), the basic
    constraints and a key usage that signs certificates only for a CA."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    now = _dt.datetime.now(_dt.UTC)
    usage = x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )
    return (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(now + _dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )


def make_ca(common_name: str, days: int = CERT_DAYS) -> tuple[Any, Any]:
    """(private key, self-signed CA certificate), EC P-256."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    cert = _cert_builder(common_name, name, key, days, ca=True).sign(key, hashes.SHA256())
    return key, cert


def make_leaf(
    ca_key: Any, ca_cert: Any, common_name: str, hosts: Iterable[str] = (), days: int = CERT_DAYS
) -> tuple[Any, Any]:
    """(private key, certificate) for common_name signed by the CA.

    With hosts: a server certificate (the router's), extendedKeyUsage
    serverAuth and clientAuth, the hosts as subjectAltNames. Without: a
    client-only certificate, clientAuth and no subjectAltName, so its key
    cannot serve as the router (clients check serverAuth and the name).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if sans:
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    builder = _cert_builder(common_name, ca_cert.subject, key, days, ca=False).add_extension(
        x509.ExtendedKeyUsage(usages), critical=False
    )
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    cert = builder.add_extension(
        x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
    ).sign(ca_key, hashes.SHA256())
    return key, cert


def write_key_pair(key: Any, cert: Any, key_path: Path, cert_path: Path) -> None:
    """Write a private key (chmod 600) and its certificate as PEM files."""
    _write(key_path, _pem_key(key), 0o600)
    _write(cert_path, _pem_cert(cert), 0o644)


def load_ca(layout: SecureLayout) -> tuple[Any, Any]:
    """(private key, certificate) of the layout's CA, e.g. to sign one more identity."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key(layout.ca_key.read_bytes(), password=None)
    return key, x509.load_pem_x509_certificate(layout.ca_cert.read_bytes())


def init_secure_dir(
    dir: str | Path,
    n_robots: int,
    namespace: str,
    *,
    hosts: Iterable[str] = ("127.0.0.1", "localhost"),
    days: int = CERT_DAYS,
    overwrite: bool = False,
) -> SecureLayout:
    """Create the CA, per-identity TLS keys, passwords and the router's ACL in dir.

    hosts go into the router's certificate only, as its subjectAltNames (its
    name as the clients connect to it, e.g. tls/127.0.0.1:PORT); every other
    identity gets a client-only certificate (see make_leaf). Refuses a dir that has a
    manifest already unless overwrite=True (every key and password is new).
    """
    _check_robots(n_robots)
    Keys(namespace)  # ValueError quoting the namespace
    hosts = _check_hosts(hosts)
    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise ValueError(f"days = {days!r}: expected a positive integer")
    root = Path(dir).resolve()
    if root.exists() and not root.is_dir():
        raise ValueError(f"dir = {str(dir)!r}: exists and is not a directory")
    if (root / MANIFEST).exists() and not overwrite:
        raise FileExistsError(
            f"{root / MANIFEST}: already initialised; expected a new folder, or "
            "zenform secure init --force to make new keys (the old ones stop working)"
        )
    root.mkdir(parents=True, exist_ok=True)
    os.chmod(root, 0o700)

    names = [ROUTER, WORLDSIM, LEADER] + [agent_identity(i) for i in range(n_robots)]
    ca_key, ca_cert = make_ca(f"zenform CA {namespace}", days)
    write_key_pair(ca_key, ca_cert, root / "ca" / "ca.key", root / "ca" / "ca.crt")

    idents: dict[str, dict[str, Any]] = {}
    lines = []
    for name in names:
        key, cert = make_leaf(ca_key, ca_cert, name, hosts if name == ROUTER else (), days)
        rel_key, rel_cert = f"certs/{name}.key", f"certs/{name}.crt"
        write_key_pair(key, cert, root / rel_key, root / rel_cert)
        password = secrets.token_urlsafe(24)  # [A-Za-z0-9_-]: no ':' nor newline
        rel_pw = f"auth/{name}.password"
        _write(root / rel_pw, password + "\n", 0o600)
        lines.append(f"{name}:{password}\n")
        robot = int(name.split("-")[1]) if name.startswith("agent-") else None
        idents[name] = {
            "role": "agent" if robot is not None else name,
            "robot": robot,
            "common_name": name,
            "username": name,
            "cert": rel_cert,
            "key": rel_key,
            "password_file": rel_pw,
        }
    _write(root / "auth" / "credentials.txt", "".join(lines), 0o600)
    acl = access_control(namespace, n_robots)
    _write(root / "access_control.json", json.dumps(acl, indent=2) + "\n", 0o600)
    for sub in ("ca", "certs", "auth"):
        os.chmod(root / sub, 0o700)

    manifest = {
        "format": FORMAT,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "namespace": namespace,
        "n_robots": n_robots,
        "hosts": list(hosts),
        "cert_days": days,
        "max_message_size": MAX_MESSAGE_SIZE,
        "max_payload": MAX_PAYLOAD,
        "ca": {"cert": "ca/ca.crt", "key": "ca/ca.key"},
        "router": {
            "identity": ROUTER,
            "credentials": "auth/credentials.txt",
            "access_control": "access_control.json",
        },
        "identities": idents,
    }
    _write(root / MANIFEST, json.dumps(manifest, indent=2) + "\n", 0o644)
    return SecureLayout.load(root)


# ------------------------------------------------------------------ overrides


def secure_overrides(
    layout_or_dir: SecureLayout | str | Path,
    identity: str,
    role: Literal["router", "client"],
) -> dict[str, Any]:
    """Config path -> value overrides of one process (for make_config(extra=...)).

    role "router" is only for the identity "router": it listens with its
    certificate, requires client certificates (mTLS) and passwords, and
    enforces the access control. role "client" is any other identity.
    """
    layout = (
        layout_or_dir
        if isinstance(layout_or_dir, SecureLayout)
        else SecureLayout.load(layout_or_dir)
    )
    if role not in ROLES:
        raise ValueError(f"role = {role!r}: expected one of {ROLES}")
    ident = layout.identity(identity)
    if (role == "router") != (identity == ROUTER):
        raise ValueError(
            f"identity = {identity!r} with role = {role!r}: only {ROUTER!r} is the router, "
            "every other identity connects as a client"
        )
    tls = "transport/link/tls"
    out: dict[str, Any] = {
        "transport/link/protocols": ["tls"],
        "scouting/multicast/enabled": False,
        f"{tls}/root_ca_certificate": str(layout.ca_cert),
        f"{tls}/enable_mtls": True,
        f"{tls}/verify_name_on_connect": True,
        f"{tls}/connect_certificate": str(ident.cert),
        f"{tls}/connect_private_key": str(ident.key),
        "transport/link/rx/max_message_size": layout.max_message_size,
        # shared-memory transport sends big payloads as SHM references, which
        # bypasses max_message_size (measured on 1.10.2): off
        "transport/shared_memory/enabled": False,
        "transport/auth/usrpwd/user": ident.name,
        "transport/auth/usrpwd/password": ident.password(),
    }
    if role == "router":
        out.update(
            {
                f"{tls}/listen_certificate": str(ident.cert),
                f"{tls}/listen_private_key": str(ident.key),
                "transport/auth/usrpwd/dictionary_file": str(layout.credentials),
                "access_control": layout.access_control(),
                "low_pass_filter": [
                    {
                        "id": "max-payload",
                        "flows": ["ingress"],
                        "messages": [PUT, DELETE, QUERY, REPLY],
                        "key_exprs": ["**"],
                        "size_limit": layout.max_payload,
                    }
                ],
            }
        )
    return out


def nested_config(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """{"a/b/c": v} -> {"a": {"b": {"c": v}}}: overrides as a Zenoh config file body."""
    out: dict[str, Any] = {}
    for path, value in overrides.items():
        *parents, leaf = path.split("/")
        node = out
        for p in parents:
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise ValueError(f"config path {path!r}: {p!r} is already a value")
            node = child
        if leaf in node:
            raise ValueError(f"config path {path!r}: given twice")
        node[leaf] = value
    return out


def write_private(path: str | Path, text: str) -> None:
    """Write a file only its owner may read (it holds a password or key)."""
    _write(Path(path), text, 0o600)
