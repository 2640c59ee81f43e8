"""zenform.transport.security and `zenform secure`: generated files, and what the router enforces.

The pure tests check the generated layout: file modes, certificates (CN,
subjectAltName, signed by the run's CA), the usrpwd dictionary, the ACL and
that every override key is accepted by zenoh's (strict) config parser.

The zenoh tests run real sessions on 127.0.0.1 against ONE embedded router
listening on tls/127.0.0.1:<free port> with the router overrides (mTLS,
usrpwd dictionary, default-deny ACL, size limits); every process is a client.
They verify, on eclipse-zenoh 1.10.2:

* no session opens without BOTH a client certificate of the run's CA and a
  valid password: plain TCP, TLS without cert and password, cert without
  password, password without cert, cert with a wrong password (zenoh.open
  raises "Unable to connect");
* certificates of another CA are refused both ways: a client cert signed by
  another CA, and a router whose cert is from another CA; a router cert of
  the right CA whose subjectAltName does not name 127.0.0.1 is refused too
  (verify_name_on_connect);
* ACL on data: agent 3's puts to robot/3/{pose,cmd,telemetry} reach the
  legitimate subscribers (agent 0, worldsim) while its puts to robot/4/cmd,
  robot/4/pose, robot/0/odom, world/clock, world/control and leader/state
  never do, although they were sent first on the same link and agent 3's
  publishers did see matching subscribers (so the puts left agent 3 and the
  router dropped them); worldsim's own world/clock and world/control arrive;
  worldsim cannot subscribe robot/*/pose;
* ACL on queryables and liveliness: agent 3's fake world/obstacles and
  world/slots queryables never answer (only worldsim's reply arrives), and
  of its tokens only robot/3/alive is seen, not robot/4/alive nor
  leader/alive;
* subjects are bound to certificate common name AND username (so
  `cert_common_names` subjects do work in this version): agent 3's cert with
  worldsim's password, worldsim's cert with agent 3's password, and the
  router's identity used as a client all connect but may do nothing;
* the real nodes work under this ACL: worldsim, leader and 3 agents, each on
  its own identity, run a short lockstep scenario to its end (obstacle query
  answered, nothing dropped);
* size: a payload of exactly wire.MAX_PAYLOAD is delivered, MAX_PAYLOAD + 1
  and 256 KiB are not (the router's low-pass filter drops them; the
  receiver here raises its own max_message_size so it is the router that
  drops), while a small message sent after them arrives.

Every wait is bounded; every session is closed at teardown.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from launch import secure as secure_cli
from tests.conftest import finish_run, launch_run, small_raw
from zenform.config.scenario import parse_scenario
from zenform.config.settings import RunSettings
from zenform.nodes.agent import AgentNode
from zenform.nodes.leader import LeaderNode
from zenform.nodes.world import WorldNode
from zenform.transport import security as S
from zenform.transport.wire import MAX_PAYLOAD, Keys
from zenform.transport.zenoh_bus import ZenohBus, free_tcp_port, make_config, open_bus, start_router

NS = "zenform/sectest"
K = Keys(NS)
N = 5
WAIT = 5.0  # s, upper bound of every wait for something expected
SETTLE = 0.5  # s, extra window in which nothing forbidden may arrive
TLS = "transport/link/tls"


def wait_for(pred: Callable[[], bool], timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


class Recorder:
    """Thread-safe list of (who, key, payload) from bus callbacks."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, str, bytes]] = []

    def cb(self, who: str) -> Callable[[str, bytes], None]:
        def on(key: str, payload: bytes) -> None:
            with self._lock:
                self.items.append((who, key, payload))

        return on

    def got(self) -> set[tuple[str, str, bytes]]:
        with self._lock:
            return set(self.items)


# ----------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def layout(tmp_path_factory: pytest.TempPathFactory) -> S.SecureLayout:
    return S.init_secure_dir(tmp_path_factory.mktemp("secure") / "run", N, NS)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> S.SecureLayout:
    """Same identities and namespace, another CA."""
    return S.init_secure_dir(tmp_path_factory.mktemp("foreign") / "run", N, NS)


@pytest.fixture(scope="module")
def router(layout: S.SecureLayout) -> Iterator[str]:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    bus = start_router([ep], extra=S.secure_overrides(layout, "router", "router"))
    try:
        yield ep
    finally:
        bus.close()


def open_client(ep: str, overrides: dict[str, Any], **bus_kw: Any) -> ZenohBus:
    return open_bus(make_config("client", connect=[ep], extra=overrides), **bus_kw)


@pytest.fixture
def clients(layout: S.SecureLayout, router: str) -> Iterator[Callable[..., ZenohBus]]:
    """clients(identity, overrides={...}, **bus_kw): an authenticated client, closed at teardown."""
    opened: list[ZenohBus] = []

    def make(identity: str, overrides: dict[str, Any] | None = None, **bus_kw: Any) -> ZenohBus:
        ov = S.secure_overrides(layout, identity, "client")
        ov.update(overrides or {})
        b = open_client(router, ov, **bus_kw)
        opened.append(b)
        return b

    try:
        yield make
    finally:
        for b in opened:
            b.close()


def refused(ep: str, overrides: dict[str, Any]) -> bool:
    """True if a client session with these overrides cannot open (closes it otherwise)."""
    try:
        bus = open_client(ep, overrides)
    except Exception as e:
        assert "Unable to connect" in str(e), e
        return True
    bus.close()
    return False


# ----------------------------------------------------------------- pure


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_layout_files(layout: S.SecureLayout) -> None:
    names = ["router", "worldsim", "leader"] + [f"agent-{i}" for i in range(N)]
    assert list(layout.identities) == names
    assert _mode(layout.root) == 0o700
    assert _mode(layout.ca_key) == 0o600
    assert _mode(layout.credentials) == 0o600
    ca = _cert(layout.ca_cert)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    lines = layout.credentials.read_text().splitlines()
    assert len(lines) == len(names)
    users = dict(line.split(":", 1) for line in lines)
    for name in names:
        ident = layout.identity(name)
        assert _mode(ident.key) == 0o600 and _mode(ident.password_file) == 0o600
        assert users[name] == ident.password() and len(ident.password()) >= 24
        cert = _cert(ident.cert)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)  # raises if not signed by the run's CA
        eku = list(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
        if name == "router":  # the only one that may serve, under the hosts' names
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]
            assert san.get_values_for_type(x509.DNSName) == ["localhost"]
            assert eku == [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        else:  # client-only: no host names, no server rights
            with pytest.raises(x509.ExtensionNotFound):
                cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
            assert eku == [ExtendedKeyUsageOID.CLIENT_AUTH]
    assert len(set(users.values())) == len(names)  # all passwords differ
    m = json.loads(layout.manifest.read_text())
    assert m["format"] == S.FORMAT and m["namespace"] == NS and m["n_robots"] == N
    assert S.SecureLayout.load(layout.root) == layout
    assert layout.identity("agent-3").robot == 3 and layout.identity("leader").robot is None


def test_acl_section(layout: S.SecureLayout) -> None:
    acl = layout.access_control()
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    put3 = rules["agent-3/ingress/put"]
    assert put3["messages"] == ["put"] and put3["flows"] == ["ingress"]
    assert set(put3["key_exprs"]) == {K.pose(3), K.cell_poses_of(3), K.cmd(3), K.telemetry(3)}
    assert rules["agent-3/ingress/token"]["key_exprs"] == [K.alive(3)]
    assert set(rules["worldsim/ingress/put"]["key_exprs"]) == {
        K.all_odom(),
        K.clock(),
        K.control(),
        K.status(),
    }
    assert rules["leader/ingress/put"]["key_exprs"] == [K.leader()]
    # nothing but agent-3's own policy grants put on robot/3/* or token robot/3/alive
    for rid, r in rules.items():
        if not rid.startswith("agent-3/") and r["flows"] == ["ingress"]:
            assert not {K.pose(3), K.cmd(3), K.alive(3)} & set(r["key_exprs"]), rid
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert "router" not in subjects
    assert subjects["agent-3"] == {
        "id": "agent-3",
        "cert_common_names": ["agent-3"],
        "usernames": ["agent-3"],
    }
    for p in acl["policies"]:
        assert p["subjects"] == [p["id"]]
        assert all(rid.startswith(p["id"] + "/") for rid in p["rules"])


def test_overrides_are_valid_zenoh_config(layout: S.SecureLayout) -> None:
    # zenoh's insert_json5 rejects unknown keys and fields, so this checks every name
    r = S.secure_overrides(layout, "router", "router")
    c = S.secure_overrides(layout.root, "agent-2", "client")
    assert r[f"{TLS}/listen_certificate"] == str(layout.identity("router").cert)
    assert r["transport/auth/usrpwd/dictionary_file"] == str(layout.credentials)
    assert c["transport/auth/usrpwd/user"] == "agent-2"
    assert c[f"{TLS}/enable_mtls"] is True and c["transport/link/protocols"] == ["tls"]
    assert "access_control" not in c and f"{TLS}/listen_private_key" not in c
    assert c["transport/link/rx/max_message_size"] == S.MAX_MESSAGE_SIZE
    assert r["low_pass_filter"][0]["size_limit"] == MAX_PAYLOAD
    for mode, ov in (("router", r), ("client", c)):
        conf = json.loads(str(make_config(mode, extra=ov)))
        assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
        assert conf["transport"]["shared_memory"]["enabled"] is False
    conf = json.loads(str(make_config("router", extra=r)))
    assert conf["access_control"]["default_permission"] == "deny"
    assert len(conf["access_control"]["rules"]) == len(layout.access_control()["rules"])
    nested = S.nested_config(c)
    assert nested["transport"]["auth"]["usrpwd"]["user"] == "agent-2"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_robots": 0}, "n_robots = 0"),
        ({"n_robots": True}, "n_robots = True"),
        ({"n_robots": 2.0}, "n_robots = 2.0"),
        ({"namespace": "zenform/r*"}, "'zenform/r\\*'"),
        ({"namespace": ""}, "namespace = ''"),
        ({"namespace": "a//b"}, "namespace = 'a//b'"),
        ({"hosts": ()}, "hosts"),
        ({"hosts": "localhost"}, "hosts = 'localhost'"),
        ({"hosts": ("bad host",)}, "host = 'bad host'"),
        ({"days": 0}, "days = 0"),
    ],
)
def test_init_validation(tmp_path: Path, kwargs: dict[str, Any], match: str) -> None:
    args: dict[str, Any] = {"n_robots": 2, "namespace": "zenform/r1"}
    args.update(kwargs)
    kw = {k: args.pop(k) for k in ("hosts", "days") if k in args}
    with pytest.raises(ValueError, match=match):
        S.init_secure_dir(tmp_path / "d", args["n_robots"], args["namespace"], **kw)
    assert not (tmp_path / "d").exists()


def test_overrides_validation(layout: S.SecureLayout, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="identity = 'agent-9'"):
        S.secure_overrides(layout, "agent-9", "client")
    with pytest.raises(ValueError, match="role = 'peer'"):
        S.secure_overrides(layout, "agent-1", "peer")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="identity = 'worldsim' with role = 'router'"):
        S.secure_overrides(layout, "worldsim", "router")
    with pytest.raises(ValueError, match="identity = 'router' with role = 'client'"):
        S.secure_overrides(layout, "router", "client")
    with pytest.raises(ValueError, match="no manifest"):
        S.secure_overrides(tmp_path, "agent-1", "client")


def test_cli_init_and_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = argparse.ArgumentParser()
    secure_cli.add_args(p)
    d = tmp_path / "sec"
    assert secure_cli.main(p.parse_args(["init", str(d), "--robots", "2", "--namespace", NS])) == 0
    layout = S.SecureLayout.load(d)
    assert list(layout.identities)[-1] == "agent-1" and layout.namespace == NS
    # a second init refuses, --force redoes it with new keys
    assert secure_cli.main(p.parse_args(["init", str(d), "--robots", "2", "--namespace", NS])) == 2
    assert "already initialised" in capsys.readouterr().err
    old = layout.identity("agent-0").password()
    argv = ["init", str(d), "--robots", "3", "--namespace", NS, "--force", "--host", "10.0.0.7"]
    assert secure_cli.main(p.parse_args(argv)) == 0
    assert S.SecureLayout.load(d).identity("agent-0").password() != old
    assert S.SecureLayout.load(d).hosts == ("10.0.0.7",)
    bad = ["init", str(tmp_path / "x"), "--robots", "0", "--namespace", NS]
    assert secure_cli.main(p.parse_args(bad)) == 2
    assert "n_robots = 0" in capsys.readouterr().err
    out = tmp_path / "a2.json"
    assert secure_cli.main(p.parse_args(["config", str(d), "agent-2", "--out", str(out)])) == 0
    assert _mode(out) == 0o600
    conf = json.loads(out.read_text())
    assert conf["mode"] == "client" and conf["transport"]["auth"]["usrpwd"]["user"] == "agent-2"
    capsys.readouterr()
    assert secure_cli.main(p.parse_args(["config", str(d), "router"])) == 0
    assert json.loads(capsys.readouterr().out)["access_control"]["enabled"] is True


def test_secured_programs_refuse_what_the_acl_would_deny_in_silence(
    layout: S.SecureLayout, capsys: pytest.CaptureFixture[str]
) -> None:
    """An agent without --robot cannot claim a slot under --secure (its
    certificate is per robot): it said "identity 'agent-None' not known".
    `zenform agents` with another namespace than the dir's started agents the
    router would deny, each waiting out its --ready-timeout; `run` refused."""
    import subprocess
    import sys

    from launch.cli import main as cli

    scenario = str(Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml")
    argv = [scenario, "--secure", str(layout.root), "--namespace", NS]
    # a process of its own: a node program sets this process's Zenoh runtime
    # (ZENOH_RUNTIME, which every run started later here would inherit)
    agent = subprocess.run(
        [sys.executable, "-m", "agent", *argv], capture_output=True, text=True, timeout=60
    )
    said = " ".join(agent.stderr.split())
    assert agent.returncode == 2 and "--secure needs --robot" in said, said
    assert "agent-None" not in said, said
    for cmd in (["agents", "--robots", "0", "--connect", "tls/127.0.0.1:1"], ["run"]):
        other = [*cmd, scenario, "--secure", str(layout.root), "--namespace", "zenform/other"]
        assert cli(other) == 2
        said = " ".join(capsys.readouterr().err.split())
        assert '--namespace "zenform/other": not the namespace of --secure' in said, said
        assert f'"{NS}" (its ACL allows no other)' in said, said


# ----------------------------------------------------------------- zenoh


def _without(ov: dict[str, Any], *keys: str) -> dict[str, Any]:
    return {k: v for k, v in ov.items() if k not in keys}


@pytest.mark.zenoh
def test_unauthenticated_sessions_are_refused(layout: S.SecureLayout, router: str) -> None:
    good = S.secure_overrides(layout, "agent-3", "client")
    cert = (f"{TLS}/connect_certificate", f"{TLS}/connect_private_key")
    pw = ("transport/auth/usrpwd/user", "transport/auth/usrpwd/password")
    port = router.rsplit(":", 1)[1]
    t0 = time.monotonic()
    assert refused(f"tcp/127.0.0.1:{port}", {})  # plain TCP to the TLS port
    assert refused(router, {f"{TLS}/root_ca_certificate": str(layout.ca_cert)})  # bare TLS
    assert refused(router, _without(good, *pw))  # certificate, no password
    no_cert = _without(good, *cert)
    no_cert[f"{TLS}/enable_mtls"] = False
    assert refused(router, no_cert)  # password, no certificate
    assert refused(router, {**good, "transport/auth/usrpwd/password": "not-the-password"})
    assert time.monotonic() - t0 < 10
    assert not refused(router, good)  # the control: the full set opens


@pytest.mark.zenoh
def test_foreign_certificates_are_refused(
    layout: S.SecureLayout, foreign: S.SecureLayout, router: str, tmp_path: Path
) -> None:
    good = S.secure_overrides(layout, "agent-3", "client")
    alien = foreign.identity("agent-3")
    # a client certificate signed by another CA (same CN, valid password)
    assert refused(
        router,
        {
            **good,
            f"{TLS}/connect_certificate": str(alien.cert),
            f"{TLS}/connect_private_key": str(alien.key),
        },
    )
    # everything from the other CA (its own password is not in our dictionary either)
    assert refused(router, S.secure_overrides(foreign, "agent-3", "client"))
    # a router with another CA's certificate: our client does not trust it
    rogue_ep = f"tls/127.0.0.1:{free_tcp_port()}"
    rogue = start_router([rogue_ep], extra=S.secure_overrides(foreign, "router", "router"))
    try:
        assert refused(rogue_ep, good)
    finally:
        rogue.close()
    # a router cert of OUR CA but for another host name: verify_name_on_connect refuses it
    ca_key, ca_cert = S.load_ca(layout)
    key, cert = S.make_leaf(ca_key, ca_cert, "router", ["router.example.invalid"])
    S.write_key_pair(key, cert, tmp_path / "r.key", tmp_path / "r.crt")
    over = S.secure_overrides(layout, "router", "router")
    over[f"{TLS}/listen_certificate"] = str(tmp_path / "r.crt")
    over[f"{TLS}/listen_private_key"] = str(tmp_path / "r.key")
    misnamed_ep = f"tls/127.0.0.1:{free_tcp_port()}"
    misnamed = start_router([misnamed_ep], extra=over)
    try:
        assert refused(misnamed_ep, good)
    finally:
        misnamed.close()


@pytest.mark.zenoh
def test_an_agent_key_cannot_serve_as_the_router(layout: S.SecureLayout, router: str) -> None:
    """A router opened with agent-3's certificate and key is refused by every client."""
    agent = layout.identity("agent-3")
    over = S.secure_overrides(layout, "router", "router")
    over[f"{TLS}/listen_certificate"] = str(agent.cert)
    over[f"{TLS}/listen_private_key"] = str(agent.key)
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    rogue = start_router([ep], extra=over)
    try:
        for who in ("worldsim", "leader", "agent-0"):
            assert refused(ep, S.secure_overrides(layout, who, "client")), who
    finally:
        rogue.close()
    # the same clients do reach the real router: the refusal is the certificate's
    assert not refused(router, S.secure_overrides(layout, "agent-0", "client"))


@pytest.mark.zenoh
def test_agent_may_publish_only_as_itself(clients: Callable[..., ZenohBus]) -> None:
    # lossless puts: with "drop", a busy machine's full queue drops some (seen in CI),
    # which would read as denied
    ws, a0, ld = clients("worldsim", congestion="block"), clients("agent-0"), clients("leader")
    a3 = clients("agent-3", congestion="block")
    rec = Recorder()
    ws.subscribe(K.all_cmds(), rec.cb("worldsim"))
    ws.subscribe(K.all_telemetry(), rec.cb("worldsim"))
    ws.subscribe(K.all_poses(), rec.cb("worldsim"))  # not worldsim's to read: denied
    a0.subscribe(K.all_poses(), rec.cb("agent-0"))
    a0.subscribe(K.odom(0), rec.cb("agent-0"))
    a0.subscribe(K.leader(), rec.cb("agent-0"))
    ld.subscribe(K.clock(), rec.cb("leader"))
    ld.subscribe(K.control(), rec.cb("leader"))
    spoofs = [
        K.cmd(4),
        K.pose(4),
        K.cell_pose(4, (0, -1)),
        K.odom(0),
        K.clock(),
        K.control(),
        K.leader(),
    ]
    legit = [K.pose(3), K.cell_pose(3, (0, -1)), K.cmd(3), K.telemetry(3)]
    # agent 3 sees the subscribers (discovery is open), so its puts do leave it
    for key in spoofs + legit:
        assert a3.wait_subscribers(key, WAIT), key
    assert ws.wait_subscribers(K.clock(), WAIT) and ws.wait_subscribers(K.control(), WAIT)
    for key in spoofs:  # first, on the same link as the legitimate ones that follow
        a3.publish(key, b"spoof")
    for key in legit:
        a3.publish(key, b"agent-3")
    ws.publish(K.clock(), b"worldsim")
    ws.publish(K.control(), b"worldsim")
    expected = {
        ("agent-0", K.pose(3), b"agent-3"),
        ("agent-0", K.cell_pose(3, (0, -1)), b"agent-3"),
        ("worldsim", K.cmd(3), b"agent-3"),
        ("worldsim", K.telemetry(3), b"agent-3"),
        ("leader", K.clock(), b"worldsim"),
        ("leader", K.control(), b"worldsim"),
    }
    assert wait_for(lambda: expected <= rec.got()), rec.got()
    time.sleep(SETTLE)
    assert rec.got() == expected


@pytest.mark.zenoh
def test_agent_cannot_impersonate_queryables_or_tokens(clients: Callable[..., ZenohBus]) -> None:
    ws, a0, a3 = clients("worldsim"), clients("agent-0"), clients("agent-3")
    a3.queryable(K.obstacles(), lambda key, req: b"fake")
    a3.queryable(K.slots(), lambda key, req: b"fake")
    ws.queryable(K.obstacles(), lambda key, req: b"world")
    alive: list[tuple[str, bool]] = []
    ws.watch_liveliness(K.all_alive(), lambda key, up: alive.append((key, up)))
    ws.watch_liveliness(K.leader_alive(), lambda key, up: alive.append((key, up)))
    for key in (K.alive(4), K.leader_alive(), K.alive(3)):
        a3.liveliness_token(key)
    assert a0.wait_queryable(K.obstacles(), WAIT)
    assert wait_for(lambda: (K.alive(3), True) in alive)
    time.sleep(SETTLE)
    assert a0.query(K.obstacles(), timeout=1.0) == [b"world"]
    assert a0.query(K.slots(), timeout=0.5) == []
    assert alive == [(K.alive(3), True)]


@pytest.mark.zenoh
def test_identity_is_cert_and_password(
    layout: S.SecureLayout, clients: Callable[..., ZenohBus]
) -> None:
    def swap(cert_of: str, password_of: str) -> dict[str, Any]:
        c, p = layout.identity(cert_of), layout.identity(password_of)
        return {
            f"{TLS}/connect_certificate": str(c.cert),
            f"{TLS}/connect_private_key": str(c.key),
            "transport/auth/usrpwd/user": p.name,
            "transport/auth/usrpwd/password": p.password(),
        }

    ws, a3 = clients("worldsim"), clients("agent-3")
    rec = Recorder()
    ws.subscribe(K.all_cmds(), rec.cb("worldsim"))
    # each of these is a valid certificate and a valid password, of different
    # identities (or of the router, which has no rights as a client)
    mixed = {
        "agent-3 cert + worldsim password": clients("agent-3", swap("agent-3", "worldsim")),
        "worldsim cert + agent-3 password": clients("agent-3", swap("worldsim", "agent-3")),
        "router as a client": clients("agent-3", swap("router", "router")),
    }
    for name, bus in mixed.items():
        assert not bus.wait_subscribers(K.cmd(3), 0.2), name  # it sees no subscriber
        bus.subscribe(K.all_cmds(), rec.cb(name))
        bus.publish(K.cmd(3), name.encode())
    assert a3.wait_subscribers(K.cmd(3), WAIT)
    a3.publish(K.cmd(3), b"agent-3")
    assert wait_for(lambda: ("worldsim", K.cmd(3), b"agent-3") in rec.got())
    time.sleep(SETTLE)
    # worldsim got agent 3's command only; each mixed session got nothing but
    # its own put (delivered locally inside that session, not via the router)
    echoes = {(name, K.cmd(3), name.encode()) for name in mixed}
    assert rec.got() == {("worldsim", K.cmd(3), b"agent-3")} | echoes


@pytest.mark.zenoh
def test_oversized_messages_are_not_delivered(clients: Callable[..., ZenohBus]) -> None:
    # the receiver accepts anything, so a drop is the router's doing; the
    # sender blocks rather than drops on congestion, so nothing is lost before
    a0 = clients("agent-0", {"transport/link/rx/max_message_size": 1 << 30})
    a3 = clients("agent-3", congestion="block")
    sizes: list[int] = []
    a0.subscribe(K.pose(3), lambda key, payload: sizes.append(len(payload)))
    assert a3.wait_subscribers(K.pose(3), WAIT)
    for n in (MAX_PAYLOAD, MAX_PAYLOAD + 1, 256 * 1024, 100):
        a3.publish(K.pose(3), b"x" * n)
    assert wait_for(lambda: 100 in sizes), sizes
    time.sleep(SETTLE)
    assert sizes == [MAX_PAYLOAD, 100]


@pytest.mark.zenoh
def test_a_lockstep_run_works_under_the_acl(
    clients: Callable[..., ZenohBus], tmp_path: Path
) -> None:
    sc = parse_scenario(small_raw(n=3, duration=2.0, dt=0.02, obstacles=[[-2.0, 0.0]]))
    settings = RunSettings(mode="lockstep")
    block = {"congestion": "block"}  # lockstep is lossless, as the launcher runs it
    world = WorldNode(clients("worldsim", **block), K, sc, settings, tmp_path, report=False)
    leader = LeaderNode(clients("leader", **block), K, sc, settings)
    agents = [AgentNode(clients(f"agent-{i}", **block), K, sc, i, settings) for i in range(3)]
    nodes = [world, leader, *agents]
    try:
        world.start(time.time())
        leader.start()
        assert all(a.start() for a in agents)  # each got worldsim's obstacle reply
        deadline = time.monotonic() + 30.0
        while not world.done and time.monotonic() < deadline:
            now = time.time()
            for node in nodes:
                node.poll(now)
            time.sleep(0.0005)
        assert world.done
        assert world.drops.total == 0
        assert world.metrics["collisions"] == 0
    finally:
        for node in nodes:
            node.close()


@pytest.mark.zenoh
def test_a_secured_lockstep_run_equals_an_open_one(tmp_path: Path) -> None:
    import subprocess
    import sys

    import numpy as np
    import tomli_w

    from zenform.law.simulate import Trajectory

    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(small_raw(n=3, duration=2.0, obstacles=[[-2.0, 0.0]])))
    sec = tmp_path / "secure"
    cli = [sys.executable, "-m", "launch.cli"]
    subprocess.run(
        [*cli, "secure", "init", str(sec), "--robots", "3", "--namespace", "zenform/secured"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    runs = {}
    for name, extra in (("open", []), ("secure", ["--secure", str(sec)])):
        out = tmp_path / f"run-{name}"
        args = [str(f), "--out", str(out), "--run-mode", "lockstep", "--quiet", "--no-report"]
        code, log = finish_run(launch_run([*args, "--no-rerun", *extra]), 180)
        assert code == 0, log[-2000:]
        runs[name] = Trajectory.load(out / "trajectory.npz")
    for field in Trajectory.FIELDS:
        assert np.array_equal(getattr(runs["open"], field), getattr(runs["secure"], field)), field


@pytest.mark.parametrize("command", ["run", "agents"])
def test_a_secure_dir_for_fewer_robots_is_refused_before_any_process_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    """Its agents beyond would each be refused by the ACL, one after the other,
    and the run found out only at its end."""
    import tomli_w

    from launch.cli import main

    d = tmp_path / "sec"
    p = argparse.ArgumentParser()
    secure_cli.add_args(p)
    assert secure_cli.main(p.parse_args(["init", str(d), "--robots", "2", "--namespace", NS])) == 0
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(small_raw(n=3, duration=1.0, dt=0.05)))
    argv = [command, str(f), "--secure", str(d), "--namespace", NS]
    if command == "run":
        argv += ["--out", str(tmp_path / "out")]
    else:
        argv += ["--robots", "0-2", "-e", "tls/127.0.0.1:7447"]
    capsys.readouterr()
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f'--secure "{d}": made for 2 robots' in err and "starts robot 2" in err, err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
