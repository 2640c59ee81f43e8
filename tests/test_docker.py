"""The container files in docker/, checked without a Docker engine.

The compose files are validated against the Compose Specification schema
(shared/schemas/compose-spec.json beside the clone); every container's command
line is run through its entrypoint with a fake `zenform` on PATH and parsed by
the real CLI parser, and compared with what the launcher gives its own nodes;
the commands of compose.yaml (and of compose.secure.yaml, with the keys
docker/secure-init.py makes) are run as local processes on loopback, the
agents with every package the `agent` image lacks blocked from import; the
Dockerfile's stages are read for what each image contains.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from launch.cli import build_parser
from tests.conftest import small_raw
from zenform.config.scenario import dump_scenario, load_scenario
from zenform.transport.zenoh_bus import free_tcp_port

yaml = pytest.importorskip("yaml")
jsonschema = pytest.importorskip("jsonschema")

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE = DOCKER / "compose.yaml"
COMPOSE_NETEM = DOCKER / "compose.netem.yaml"
COMPOSE_SECURE = DOCKER / "compose.secure.yaml"
NETEM_ENTRYPOINT = DOCKER / "netem-entrypoint.sh"
SECURE_INIT = DOCKER / "secure-init.py"
README = DOCKER / "README.md"
SCHEMA = ROOT.parent / "shared" / "schemas" / "compose-spec.json"
PAPER = ROOT / "scenarios" / "paper.toml"
IMAGE_SCENARIOS = "/opt/zenform/scenarios"
IMAGE_UID = 10001
NODE_SERVICES = ("worldsim", "leader", "agent")
# what the agent image must not carry (import names)
HEAVY = ("rerun", "pyarrow", "matplotlib", "scipy")
OWN_PACKAGES = ("zenform", "agent", "leader", "worldsim", "launch")

# --- compose helpers --------------------------------------------------------

_VAR = re.compile(
    r"\$(?:(?P<dollar>\$)|\{(?P<name>[A-Za-z_]\w*)(?:(?P<op>:?-)(?P<default>[^}]*))?\}"
    r"|(?P<bare>[A-Za-z_]\w*))"
)


def interpolate(value: Any, env: dict[str, str] | None = None) -> Any:
    """Compose's variable interpolation of every string value, with `env` (default: none set)."""
    env = env or {}
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match[str]) -> str:
        if m["dollar"]:
            return "$"
        name = m["name"] or m["bare"]
        if name in env and (env[name] or m["op"] != ":-"):
            return env[name]
        if m["op"]:
            return m["default"]
        raise AssertionError(f"${{{name}}} in {value!r} has no default")

    out = _VAR.sub(sub, value)
    assert "${" not in out.replace("$${", ""), f"unsupported interpolation in {value!r}"
    return out


def load_yaml(path: Path) -> dict[str, Any]:
    doc = yaml.safe_load(path.read_text())
    assert isinstance(doc, dict), path
    return doc


# sequences compose merges (union) rather than replaces when a later file overrides
_UNION_KEYS = {"cap_add", "cap_drop", "devices", "dns", "expose", "ports", "security_opt"}


def merge(base: Any, override: Any, key: str | None = None) -> Any:
    """`docker compose -f base -f override`: mappings merge, some lists union, the rest replace."""
    if isinstance(base, dict) and isinstance(override, dict):
        out = dict(base)
        for k, v in override.items():
            out[k] = merge(base[k], v, k) if k in base else v
        return out
    if isinstance(base, list) and isinstance(override, list) and key in _UNION_KEYS:
        return base + [x for x in override if x not in base]
    return override


def base_doc(env: dict[str, str] | None = None) -> dict[str, Any]:
    return interpolate(load_yaml(COMPOSE), env)


def merged_doc(env: dict[str, str] | None = None) -> dict[str, Any]:
    return interpolate(merge(load_yaml(COMPOSE), load_yaml(COMPOSE_NETEM)), env)


def secure_doc(env: dict[str, str] | None = None) -> dict[str, Any]:
    return interpolate(load_yaml(COMPOSE_SECURE), env)


ALL_DOCS: dict[str, Callable[[], dict[str, Any]]] = {
    "compose": base_doc,
    "netem": merged_doc,
    "secure": secure_doc,
}


def words(value: str | list[str] | None) -> list[str]:
    if value is None:
        return []
    return shlex.split(value) if isinstance(value, str) else [str(v) for v in value]


def environment(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def mounts(service: dict[str, Any]) -> dict[str, tuple[str, bool]]:
    """target → (source, read-only) of a service's short-syntax volumes."""
    out = {}
    for v in service.get("volumes") or []:
        assert isinstance(v, str), f"long volume syntax not handled here: {v}"
        source, target, *mode = v.split(":")
        out[target] = (source, mode == ["ro"])
    return out


def agent_services(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {n: s for n, s in doc["services"].items() if re.fullmatch(r"agent(-\d+)?", n)}


# --- a sandbox that runs entrypoints with fake programs ---------------------

_FAKE = """#!{python}
import json, os, sys
with open(os.environ["ARGV_LOG"], "a") as f:
    f.write(json.dumps([os.path.basename(sys.argv[0]), *sys.argv[1:]]) + "\\n")
sys.exit(int(os.environ.get("FAKE_" + os.path.basename(sys.argv[0]).upper() + "_RC", "0")))
"""


class Sandbox:
    """A PATH with the docker/*.sh scripts and fake zenform/tc that log their argv."""

    def __init__(self, tmp: Path) -> None:
        self.bin = tmp / "bin"
        self.bin.mkdir(parents=True)
        self.log = tmp / "argv.log"
        for script in DOCKER.glob("*.sh"):
            self.install(script.name, script.read_text())
        for fake in ("zenform", "tc", "secure-init.py"):
            self.install(fake, _FAKE.format(python=sys.executable))

    def install(self, name: str, text: str) -> None:
        p = self.bin / name
        p.write_text(text)
        p.chmod(0o755)

    def run(
        self, argv: list[str], env: dict[str, str] | None = None
    ) -> subprocess.CompletedProcess:
        full_env = {
            "PATH": f"{self.bin}{os.pathsep}{os.environ.get('PATH', '/usr/bin:/bin')}",
            "ARGV_LOG": str(self.log),
            **(env or {}),
        }
        return subprocess.run(
            argv, env=full_env, capture_output=True, text=True, timeout=30, cwd=self.bin
        )

    def calls(self) -> list[list[str]]:
        if not self.log.exists():
            return []
        return [json.loads(line) for line in self.log.read_text().splitlines()]

    def program_argv(self, program: str = "zenform") -> list[str]:
        calls = [c for c in self.calls() if c[0] == program]
        assert len(calls) == 1, self.calls()
        return calls[0][1:]


def container_argv(
    service: dict[str, Any], tmp: Path, env: dict[str, str] | None = None
) -> tuple[Sandbox, subprocess.CompletedProcess]:
    """Run what the container would run (entrypoint + command) in a sandbox."""
    sandbox = Sandbox(tmp)
    entrypoint = words(service.get("entrypoint")) or dockerfile_json("ENTRYPOINT")
    argv = [*entrypoint, *words(service.get("command"))]
    proc = sandbox.run(argv, {**environment(service), **(env or {})})
    return sandbox, proc


def invocations(doc: dict[str, Any], tmp: Path) -> dict[str, list[str]]:
    """service → the argv its container hands to `zenform` (or secure-init.py)."""
    out = {}
    for name, service in doc["services"].items():
        sandbox, proc = container_argv(service, tmp / name)
        assert proc.returncode == 0, f"{name}: {proc.stderr}"
        program = "secure-init.py" if name == "secure-init" else "zenform"
        out[name] = sandbox.program_argv(program)
    return out


def parse_cli(argv: list[str]) -> Any:
    try:
        return build_parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"`zenform {shlex.join(argv)}` is not a valid invocation (exit {exc.code})")


def repo_path(image_path: Path | str) -> Path:
    s = str(image_path)
    assert s.startswith(IMAGE_SCENARIOS + "/"), f"{s}: scenarios live in {IMAGE_SCENARIOS}"
    return ROOT / "scenarios" / s[len(IMAGE_SCENARIOS) + 1 :]


def secure_init_parser() -> Any:
    """docker/secure-init.py's own argument parser (the script, loaded as a module)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("secure_init", SECURE_INIT)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.build_parser()


# --- Dockerfile helpers -----------------------------------------------------


def dockerfile_lines() -> list[str]:
    """Instructions with continuation lines joined, comments dropped."""
    out, buf = [], ""
    for raw in DOCKERFILE.read_text().splitlines():
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        if s.endswith("\\"):
            buf += s[:-1] + " "
            continue
        out.append(buf + s)
        buf = ""
    assert not buf, "dangling line continuation"
    return out


def dockerfile_stages() -> list[dict[str, Any]]:
    stages: list[dict[str, Any]] = []
    for line in dockerfile_lines():
        instr, _, rest = line.partition(" ")
        if instr.upper() == "FROM":
            m = re.fullmatch(r"(?:--platform=\S+\s+)?(\S+)(?:\s+AS\s+(\S+))?", rest.strip(), re.I)
            assert m, line
            name = (m[2] or str(len(stages))).lower()
            stages.append({"from": m[1], "name": name, "instr": []})
        else:
            assert stages, f"{line!r} before the first FROM"
            stages[-1]["instr"].append((instr.upper(), rest.strip()))
    return stages


def stage_chain(name: str | None = None) -> list[dict[str, Any]]:
    """The stages an image target is built on, its base image's stage first."""
    stages = dockerfile_stages()
    by_name = {s["name"]: s for s in stages}
    stage = by_name[name] if name else stages[-1]  # no --target: the last stage
    chain = [stage]
    while chain[0]["from"].lower() in by_name:
        chain.insert(0, by_name[chain[0]["from"].lower()])
    return chain


def chain_instr(chain: list[dict[str, Any]], kind: str) -> list[str]:
    return [rest for s in chain for instr, rest in s["instr"] if instr == kind]


def dockerfile_json(kind: str, target: str | None = None) -> list[str]:
    values = chain_instr(stage_chain(target), kind)
    assert values, f"no {kind} in the image"
    return json.loads(values[-1])  # exec (JSON) form, the last one wins


def pip_installs(target: str | None) -> list[list[str]]:
    """Every `pip install` of an image target, as its words (RUN --mount=... dropped)."""
    out = []
    for run in chain_instr(stage_chain(target), "RUN"):
        for part in re.split(r"&&|;", run):
            w = shlex.split(part)
            while w and w[0].startswith("--mount="):
                w.pop(0)
            if w[:2] == ["pip", "install"]:
                out.append(w[2:])
    return out


def agent_image_packages() -> set[str]:
    """The distributions the agent image installs by name (besides zenform --no-deps)."""
    names = set()
    for args in pip_installs("agent"):
        names |= {a for a in args if not a.startswith(("-", "/"))}
    return {normalise(n) for n in names}


def normalise(dist: str) -> str:
    return re.sub(r"[-_.]+", "-", dist).lower()


BUILD_TOOLS = re.compile(
    r"\b(gcc|g\+\+|cc|c\+\+|clang|build-essential|make|cmake|gfortran|[\w.+-]+-dev)\b"
)

# --- compose: schema --------------------------------------------------------


@pytest.fixture(scope="module")
def validator() -> Any:
    if not SCHEMA.exists():
        pytest.skip(f"Compose schema not found at {SCHEMA} (CI puts shared/ beside the clone)")
    schema = json.loads(SCHEMA.read_text())
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft7Validator)
    cls.check_schema(schema)
    return cls(schema)


BIND_RESULTS = {"ZENFORM_RESULTS": "/srv/runs", "ZENFORM_UID": "1000", "ZENFORM_GID": "1000"}


@pytest.mark.parametrize(
    "doc",
    [
        pytest.param(lambda: load_yaml(COMPOSE), id="compose.yaml"),
        pytest.param(base_doc, id="compose.yaml-interpolated"),
        pytest.param(lambda: base_doc(BIND_RESULTS), id="compose.yaml-bind-results"),
        pytest.param(lambda: load_yaml(COMPOSE_NETEM), id="compose.netem.yaml"),
        pytest.param(
            lambda: interpolate(load_yaml(COMPOSE_NETEM)), id="compose.netem-interpolated"
        ),
        pytest.param(merged_doc, id="merged"),
        pytest.param(lambda: load_yaml(COMPOSE_SECURE), id="compose.secure.yaml"),
        pytest.param(secure_doc, id="compose.secure-interpolated"),
        pytest.param(
            lambda: secure_doc({"ZENFORM_SECURE_SRC": "/srv/keys", **BIND_RESULTS}),
            id="compose.secure-host-keys",
        ),
    ],
)
def test_compose_matches_the_compose_spec(validator, doc):
    errors = sorted(validator.iter_errors(doc()), key=lambda e: list(e.absolute_path))
    assert not errors, "\n".join(f"{list(e.absolute_path)}: {e.message}" for e in errors)


def test_every_compose_file_is_validated():
    assert {p.name for p in DOCKER.glob("compose*.y*ml")} == {
        COMPOSE.name,
        COMPOSE_NETEM.name,
        COMPOSE_SECURE.name,
    }


@pytest.mark.parametrize(
    "breakage",
    [
        lambda d: d["services"]["agent"].update(replicas=15),  # not a service key
        lambda d: d["services"]["worldsim"]["depends_on"]["router"].update(condition="healthy"),
        lambda d: d["services"]["router"].update(healthcheck={"test": "x", "every": "2s"}),
    ],
    ids=["replicas-misplaced", "bad-condition", "unknown-healthcheck-key"],
)
def test_the_schema_check_can_fail(validator, breakage):
    doc = base_doc()
    breakage(doc)
    assert list(validator.iter_errors(doc)), "the schema let a broken file through"


# --- compose: shape -----------------------------------------------------------


def test_compose_shape():
    for path in (COMPOSE, COMPOSE_NETEM, COMPOSE_SECURE):
        assert "version" not in load_yaml(path), f"{path.name}: `version` is obsolete"
    assert base_doc()["name"] == "zenform"
    assert secure_doc()["name"] == "zenform-secure"  # its own containers and volumes
    assert set(base_doc()["services"]) == {"router", *NODE_SERVICES}
    n = load_scenario(PAPER).n_robots
    assert set(secure_doc()["services"]) == {
        "secure-init",
        "router",
        "worldsim",
        "leader",
        *(f"agent-{i}" for i in range(n)),
    }
    agent = base_doc()["services"]["agent"]
    for key in ("container_name", "hostname", "ports"):  # fixed per container: no replicas
        assert key not in agent, f"agent.{key} breaks --scale"
    stages = {s["name"] for s in dockerfile_stages()}
    target_of: dict[str, str] = {}
    for label, doc in ALL_DOCS.items():
        for name, service in doc()["services"].items():
            build = service["build"]
            assert build["dockerfile"] == "docker/Dockerfile", (label, name)
            assert (COMPOSE.parent / build["context"]).resolve() == ROOT, (label, name)
            assert build["target"] in stages, (label, name)
            # one tag, one target: else a build of one file overwrites another's image
            assert target_of.setdefault(service["image"], build["target"]) == build["target"]
    assert target_of == {
        "zenform:latest": "runtime",
        "zenform:agent": "agent",
        "zenform:netem": "netem",
    }
    for doc in (base_doc(), secure_doc()):
        for name, service in agent_services(doc).items():
            assert service["build"]["target"] == "agent", name  # the slim image
    merged_agent = merged_doc()["services"]["agent"]
    assert merged_agent["build"]["target"] == "netem"
    assert "NET_ADMIN" in merged_agent["cap_add"]


def test_dependencies_and_healthchecks():
    for label, make in ALL_DOCS.items():
        services = make()["services"]
        for name, service in services.items():
            deps = service.get("depends_on") or {}
            assert isinstance(deps, dict), f"{label}:{name}: depends_on with conditions"
            for dep, spec in deps.items():
                assert dep in services, f"{label}:{name} depends on unknown {dep}"
                if spec["condition"] == "service_healthy":
                    test = services[dep]["healthcheck"]["test"]
                    assert test[:3] == ["CMD", "python", "-c"], test
                    compile(test[3], "healthcheck", "exec")
        # worldsim waits for the router; agents for the router and worldsim (they
        # claim their slot from it); nothing waits for an agent
        assert services["worldsim"]["depends_on"]["router"]["condition"] == "service_healthy"
        for name, agent in agent_services({"services": services}).items():
            assert agent["depends_on"]["router"]["condition"] == "service_healthy", name
            assert agent["depends_on"]["worldsim"]["condition"] == "service_started", name
        for service in services.values():
            assert not set(service.get("depends_on") or {}) & set(agent_services(make()))


def test_agents_default_to_the_scenarios_robot_count():
    n = load_scenario(PAPER).n_robots
    assert n == 15
    agent = base_doc()["services"]["agent"]
    # `docker compose up` alone runs every robot of paper.toml
    assert agent["deploy"]["replicas"] == n
    assert agent.get("scale", n) == n
    assert len(agent_services(secure_doc())) == n


def test_no_reverse_dns_anywhere():
    assert not (DOCKER / "agent-entrypoint.sh").exists()
    lookups = re.compile(r"\bgetent\b|\bnslookup\b|\bdig\s|hostname\s+-[iI]|gethostbyaddr|PTR")
    for path in DOCKER.iterdir():
        if path.name == "README.md":
            continue
        assert not lookups.search(path.read_text()), f"{path.name} looks names up"
    ignore = (ROOT / ".dockerignore").read_text()
    for entry in re.findall(r"^!(docker/\S+)$", ignore, re.M):
        assert (ROOT / entry).exists(), f".dockerignore keeps {entry}, which does not exist"


# --- compose: every command is a real CLI invocation ------------------------


@pytest.mark.parametrize("label", list(ALL_DOCS))
def test_every_container_command_is_a_valid_cli_invocation(tmp_path, label):
    doc = ALL_DOCS[label]()
    for name, argv in invocations(doc, tmp_path).items():
        if name == "secure-init":
            secure_init_parser().parse_args(argv)
            continue
        ns = parse_cli(argv)
        assert ns.command == re.sub(r"-\d+$", "", name), argv
        if ns.command != "router":
            scenario = repo_path(ns.scenario)
            assert scenario.is_file(), f"{name}: {ns.scenario} → {scenario} does not exist"
            assert load_scenario(scenario, ns.overrides).n_robots > 0


@pytest.mark.parametrize("label", list(ALL_DOCS))
def test_the_nodes_form_one_run(tmp_path, label):
    doc = ALL_DOCS[label]()
    argvs = invocations(doc, tmp_path)
    argvs.pop("secure-init", None)
    parsed = {k: parse_cli(v) for k, v in argvs.items()}
    router = parsed.pop("router")
    proto = "tls" if label == "secure" else "tcp"
    ports = {int(e.rsplit(":", 1)[1]) for e in router.listen if e.startswith(f"{proto}/0.0.0.0:")}
    assert ports, f"router must listen on all interfaces: {router.listen}"
    nodes = list(parsed.values())
    assert len({str(n.scenario) for n in nodes}) == 1, "one scenario for every process"
    assert len({tuple(n.overrides) for n in nodes}) == 1, "one --set for every process"
    assert len({n.namespace for n in nodes}) == 1, "one namespace for every process"
    for ns in nodes:
        assert ns.mode == "client" and ns.connect, ns
        for endpoint in ns.connect:
            m = re.fullmatch(rf"{proto}/([\w.-]+):(\d+)", endpoint)
            assert m and m[1] == "router" and int(m[2]) in ports, endpoint
    world = parsed["worldsim"]
    assert world.run_mode == "realtime"
    assert str(world.out).startswith("/data/"), "results go to the volume at /data"
    assert "/data" in mounts(doc["services"]["worldsim"])
    # worldsim waits for its agents, and an agent for worldsim, long enough for 15
    # containers to start, and not for ever
    assert 60 <= world.start_timeout <= 300
    for name, ns in parsed.items():
        if ns.command == "agent":
            assert 60 <= ns.ready_timeout <= 300, name


def _launcher_argvs(tmp_path: Path, namespace: str, overrides: list[str]) -> dict[str, list]:
    """The argv `zenform run --run-mode realtime` hands worldsim, leader and agent 0
    (its Child recorded, a no-op process started instead)."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(tomli_w.dumps(small_raw(n=2, duration=1.0, dt=0.05)))
    sets = [a for o in overrides for a in ("--set", o)]
    run_args = [
        str(scenario),
        "--out",
        str(tmp_path / "out"),
        "--run-mode",
        "realtime",
        "--namespace",
        namespace,
        *sets,
        "--no-rerun",  # compose records no run.rrd (docker/README.md, "Results")
        "--quiet",
    ]
    code = f"""
import json, sys
import launch.main as lm
from launch.cli import build_parser
seen = {{}}
class Recorder(lm.Child):
    def __init__(self, name, argv, log=None, env=None, mode="ab", nice=0):
        seen[name] = argv
        super().__init__(name, [sys.executable, "-c", ""], log, env, mode, nice)
lm.Child = Recorder
lm.run(build_parser().parse_args(["run", *{run_args!r}]))
print("ARGVS" + json.dumps(seen))
"""
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("ARGVS")]
    assert line, proc.stdout + proc.stderr
    seen = json.loads(line[0][5:])
    out = {}
    for name in ("worldsim", "leader", "agent-0"):
        argv = seen[name]
        assert argv[1] == "-m", argv  # python -m <program> ARGS
        out[name.split("-")[0]] = [argv[2], *argv[3:]]
    return out


# what compose cannot or need not take from the launcher, and why:
# scenario (a path in the image), connect (the router service), run_token (the
# launcher's random token; only these containers are on the compose network),
# robot (claimed), out (/data), start_timeout/ready_timeout (15 containers start
# slower than 15 processes), secure/identity (compared in the secure file),
# overrides (the launcher hands on the resolved scenario instead: checked below),
# force (the launcher clears --out itself; compose's worldsim clears its volume's)
DIFFERENT = {
    "force",
    "scenario",
    "overrides",
    "connect",
    "run_token",
    "robot",
    "out",
    "start_timeout",
    "ready_timeout",
    "secure",
    "identity",
}


@pytest.mark.zenoh
@pytest.mark.parametrize("label", list(ALL_DOCS))
def test_nodes_get_what_the_launcher_gives_its_own_in_realtime(tmp_path, label):
    doc = ALL_DOCS[label]()
    ours = {
        k: parse_cli(v)
        for k, v in invocations(doc, tmp_path / "c").items()
        if k not in ("router", "secure-init")
    }
    world = ours["worldsim"]
    theirs = _launcher_argvs(tmp_path, world.namespace, world.overrides)
    # what compose's --set does, the launcher's resolved scenario holds
    resolved = dump_scenario(load_scenario(tmp_path / "s.toml", world.overrides))
    for kind, argv in theirs.items():
        launched = parse_cli(argv)
        assert launched.overrides == [], f"{kind}: {argv}"
        assert Path(launched.scenario).read_text() == resolved, kind
    for name, ns in ours.items():
        kind = ns.command
        want = vars(parse_cli(theirs[kind]))
        got = vars(ns)
        keys = (set(got) | set(want)) - DIFFERENT
        diff = {k: (got.get(k), want.get(k)) for k in keys if got.get(k) != want.get(k)}
        assert not diff, f"{label}:{name} (compose, launcher): {diff}"
        assert ns.batch and ns.congestion == "drop"  # the point of the comparison
    # a second `up` reuses the volume: without --force worldsim would refuse it
    assert world.force, f"{label}: worldsim without --force"
    if label == "secure":
        assert all(ns.secure == Path("/secure") for ns in ours.values())


def test_agents_claim_their_robot(tmp_path):
    for label in ("compose", "netem"):
        argv = invocations(ALL_DOCS[label](), tmp_path / label)["agent"]
        ns = parse_cli(argv)
        assert ns.robot is None and ns.identity is None, f"{label}: the agent must claim a slot"
    # secured: one service per robot, since the certificate names the robot
    doc = secure_doc()
    argvs = invocations(doc, tmp_path / "secure")
    for name in agent_services(doc):
        ns = parse_cli(argvs[name])
        assert ns.robot == int(name.split("-")[1]), (name, argvs[name])
        assert ns.identity is None  # agent-<robot>, the certificate's name


def test_results_volume_and_uid():
    doc = base_doc()
    world = doc["services"]["worldsim"]
    assert mounts(world)["/data"] == ("runs", False)
    assert "runs" in doc["volumes"]
    assert world["user"] == f"{IMAGE_UID}:{IMAGE_UID}"  # the image's user owns the volume
    bound = base_doc(BIND_RESULTS)["services"]["worldsim"]
    assert mounts(bound)["/data"] == ("/srv/runs", False)
    assert bound["user"] == "1000:1000"
    # only worldsim writes; the secured worldsim must own its key: no other user
    secured = secure_doc(BIND_RESULTS)["services"]["worldsim"]
    assert mounts(secured)["/data"] == ("/srv/runs", False)
    assert "user" not in secured
    assert "runs" in secure_doc()["volumes"]


def _identity(ns: Any) -> str:
    """The secure identity a parsed `zenform` invocation runs as."""
    if ns.command == "router":
        return "router"
    if ns.identity:
        return ns.identity
    return f"agent-{ns.robot}" if ns.command == "agent" else ns.command


def test_secure_variant_mounts_each_identity_its_own_keys(tmp_path):
    doc = secure_doc()
    services = doc["services"]
    init = services["secure-init"]
    argvs = invocations(doc, tmp_path)
    init_args = secure_init_parser().parse_args(argvs["secure-init"])
    assert init.get("user") in ("0", "0:0", "root")  # reads any owner's keys, chowns
    assert init_args.owner == (IMAGE_UID, IMAGE_UID)
    init_mounts = mounts(init)
    assert init_mounts[str(init_args.full)] == ("secure", False)
    assert (
        secure_doc({"ZENFORM_SECURE_SRC": "/srv/keys"})["services"]["secure-init"]["volumes"][0]
        == f"/srv/keys:{init_args.full}"
    )
    out = {
        target.rsplit("/", 1)[1]: source
        for target, (source, _) in init_mounts.items()
        if target.startswith(f"{init_args.out}/")
    }
    identities = {"router", "worldsim", "leader"} | {f"agent-{i}" for i in range(init_args.robots)}
    assert set(out) == identities
    assert set(out.values()) | {"secure", "runs"} == set(doc["volumes"])
    # every other service: its own identity's volume, read-only, at its --secure
    for name, service in services.items():
        if name == "secure-init":
            continue
        assert service["depends_on"]["secure-init"]["condition"] == (
            "service_completed_successfully"
        )
        ns = parse_cli(argvs[name])
        ident = _identity(ns)
        keys = [(t, s) for t, (s, _) in mounts(service).items() if s.startswith("secure")]
        assert keys == [(str(ns.secure), out[ident])], (name, keys)
        assert mounts(service)[str(ns.secure)][1], f"{name}: keys mounted read-only"
        assert "user" not in service  # the image's user, the owner of the copies
        if ns.command != "router":
            assert ns.namespace == init_args.namespace
    world = parse_cli(argvs["worldsim"])
    assert init_args.robots == load_scenario(repo_path(world.scenario)).n_robots
    assert init_args.hosts == ["router"]  # the name the clients verify on connect


# --- secure-init.py, for real -------------------------------------------------


def _fake_volumes(root: Path, names: set[str]) -> tuple[Path, Path]:
    full, out = root / "full", root / "out"
    for name in names:
        (out / name).mkdir(parents=True)
    return full, out


def _secure_init(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SECURE_INIT), *args], capture_output=True, text=True, timeout=120
    )


def test_secure_init_splits_the_keys_per_identity(tmp_path):
    from zenform.transport.security import SecureLayout, secure_overrides

    names = {"router", "worldsim", "leader", "agent-0", "agent-1"}
    full, out = _fake_volumes(tmp_path, names)
    owner = (IMAGE_UID, IMAGE_UID) if os.geteuid() == 0 else (os.getuid(), os.getgid())
    args = [
        "--full",
        str(full),
        "--out",
        str(out),
        "--namespace",
        "zenform/demo",
        "--robots",
        "2",
        "--host",
        "router",
        "--owner",
        f"{owner[0]}:{owner[1]}",
    ]
    (out / "agent-1" / "stale.key").write_text("from an earlier run")
    proc = _secure_init(*args)
    assert proc.returncode == 0, proc.stderr
    layout = SecureLayout.load(full)
    assert layout.namespace == "zenform/demo" and "router" in layout.hosts
    for name in names:
        folder = out / name
        files = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
        mine = {
            "manifest.json",
            "ca/ca.crt",
            f"certs/{name}.crt",
            f"certs/{name}.key",
            f"auth/{name}.password",
        }
        if name == "router":
            mine |= {"auth/credentials.txt", "access_control.json"}
        assert files == mine, name  # no CA key, no other identity's key, nothing stale
        role = "router" if name == "router" else "client"
        for key, value in secure_overrides(folder, name, role).items():
            if isinstance(value, str) and value.startswith("/"):
                assert Path(value).is_file() and folder in Path(value).parents, (name, key)
        for p in [folder, *folder.rglob("*")]:
            st = p.stat()
            assert (st.st_uid, st.st_gid) == owner, p
            if p.is_dir():
                assert st.st_mode & 0o777 == 0o700, p
            elif p.suffix in (".key", ".password") or p.name == "credentials.txt":
                assert st.st_mode & 0o777 == 0o600, p
    # again: the keys are kept, the copies made anew
    ca = layout.ca_cert.read_bytes()
    (out / "leader" / "certs" / "leader.key").unlink()
    proc = _secure_init(*args)
    assert proc.returncode == 0, proc.stderr
    assert layout.ca_cert.read_bytes() == ca
    assert (out / "leader" / "certs" / "leader.key").is_file()


def _init_args(full: Path, out: Path, **change: str) -> list[str]:
    opts = {
        "full": str(full),
        "out": str(out),
        "namespace": "zenform/demo",
        "robots": "2",
        "owner": f"{os.getuid()}:{os.getgid()}",
        **change,
    }
    hosts = ["--host", "router", *(["--host", opts.pop("host")] if "host" in opts else [])]
    return [*(a for k, v in opts.items() for a in (f"--{k}", v)), *hosts]


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"namespace": "zenform/other"}, "namespace zenform/demo, expected zenform/other"),
        ({"robots": "3"}, "2 robots, expected 3"),
        ({"host": "elsewhere"}, "does not name elsewhere"),
    ],
)
def test_secure_init_refuses_keys_of_another_run(tmp_path, change, reason):
    full, out = _fake_volumes(tmp_path, {"router", "worldsim", "leader", "agent-0", "agent-1"})
    assert _secure_init(*_init_args(full, out)).returncode == 0
    proc = _secure_init(*_init_args(full, out, **change))
    assert proc.returncode == 2 and reason in proc.stderr, proc.stderr


def test_secure_init_needs_a_volume_per_identity(tmp_path):
    full, out = _fake_volumes(tmp_path, {"router", "worldsim", "leader", "agent-0"})
    proc = _secure_init(*_init_args(full, out))
    assert proc.returncode == 2 and "agent-1" in proc.stderr


@pytest.mark.skipif(os.geteuid() != 0, reason="chown to the image's uid needs root")
def test_the_image_user_reads_its_key_and_no_one_else(tmp_path):
    python = shutil.which("python3", path="/usr/bin:/bin")
    if python is None:
        pytest.skip("no system python3 to run as another uid")
    root = Path(tempfile.mkdtemp(dir="/tmp", prefix="zenform-secure-"))
    try:
        root.chmod(0o755)  # traversable by the image's uid
        full, out = _fake_volumes(root, {"router", "worldsim", "leader", "agent-0"})
        out.chmod(0o755)
        proc = _secure_init(
            "--full",
            str(full),
            "--out",
            str(out),
            "--namespace",
            "zenform/d",
            "--robots",
            "1",
            "--host",
            "router",
        )
        assert proc.returncode == 0, proc.stderr
        key = out / "agent-0" / "certs" / "agent-0.key"

        def read_as(uid: int) -> int:
            return subprocess.run(
                [python, "-c", f"open({str(key)!r}).read()"],
                user=uid,
                group=uid,
                capture_output=True,
                timeout=30,
            ).returncode

        assert read_as(IMAGE_UID) == 0, "the image's user cannot read its key"
        assert read_as(IMAGE_UID + 1) != 0, "another uid can read the key"
    finally:
        shutil.rmtree(root)


# --- the entrypoint scripts ---------------------------------------------------


def test_netem_entrypoint_is_posix_sh():
    assert NETEM_ENTRYPOINT.read_text().startswith("#!/bin/sh\n")
    subprocess.run(["sh", "-n", str(NETEM_ENTRYPOINT)], check=True, timeout=10)


def test_secure_init_is_an_executable_script():
    assert SECURE_INIT.read_text().startswith("#!/usr/bin/env python3\n")
    assert os.access(SECURE_INIT, os.X_OK)


def test_netem_entrypoint_shapes_then_starts_the_agent(tmp_path):
    agent = merged_doc()["services"]["agent"]
    sandbox, proc = container_argv(agent, tmp_path / "default")
    assert proc.returncode == 0, proc.stderr
    calls = sandbox.calls()
    assert calls[0] == [
        "tc", "qdisc", "add", "dev", "eth0", "root", "netem",
        "delay", "50ms", "10ms", "loss", "0%",
    ]  # fmt: skip
    assert calls[-1][:2] == ["zenform", "agent"] and "--robot" not in calls[-1]
    # the variables compose is run with reach tc
    env = {"NETEM_DELAY": "120ms", "NETEM_JITTER": "5ms", "NETEM_LOSS": "2%"}
    agent = merged_doc(env)["services"]["agent"]
    sandbox, proc = container_argv(agent, tmp_path / "set")
    assert proc.returncode == 0, proc.stderr
    assert sandbox.calls()[0][-4:] == ["120ms", "5ms", "loss", "2%"]


def test_netem_entrypoint_stops_when_tc_fails(tmp_path):
    agent = merged_doc()["services"]["agent"]
    sandbox, proc = container_argv(agent, tmp_path, {"FAKE_TC_RC": "1"})
    assert proc.returncode == 1 and "NET_ADMIN" in proc.stderr
    assert [c[0] for c in sandbox.calls()] == ["tc"]


# --- the Dockerfile -----------------------------------------------------------

PINNED = re.compile(r"python:3\.11\.\d+-slim-bookworm(@sha256:[0-9a-f]{64})?")


def test_dockerfile_base_is_pinned():
    bases = {s["from"] for s in dockerfile_stages()} - {s["name"] for s in dockerfile_stages()}
    assert len(bases) == 1, f"one base image for every stage: {bases}"
    (base,) = bases
    # an exact tag (and a digest if given): a rebuild gets the same Python and Debian
    assert PINNED.fullmatch(base), base
    assert base in README.read_text().replace("@sha256:<digest>", "")


def test_dockerfile_stages():
    stages = [s["name"] for s in dockerfile_stages()]
    assert stages[-1] == "runtime", "no --target builds everything"
    assert {"builder", "base", "agent", "netem", "runtime"} <= set(stages)
    assert [s["name"] for s in stage_chain("netem")][-2:] == ["agent", "netem"]
    builder = dockerfile_stages()[0]
    runs = [rest for instr, rest in builder["instr"] if instr == "RUN"]
    assert any(re.search(r"pip wheel \. (-w|--wheel-dir) /wheels", r) for r in runs), runs


@pytest.mark.parametrize("target", [None, "agent", "netem"], ids=["default", "agent", "netem"])
def test_dockerfile_image(target):
    chain = stage_chain(target)
    assert PINNED.fullmatch(chain[0]["from"]), chain[0]["from"]
    assert all(s["name"] != "builder" for s in chain), "the builder is not part of the image"
    users = chain_instr(chain, "USER")
    assert users and users[-1].split(":")[0] not in {"root", "0"}, users
    assert dockerfile_json("ENTRYPOINT", target) == ["zenform"]
    assert dockerfile_json("CMD", target) == ["--help"]
    assert chain_instr(chain, "WORKDIR")[-1] == "/home/zenform"
    runs = chain_instr(chain, "RUN")
    assert any(re.search(rf"useradd .*--uid {IMAGE_UID}\b.* zenform\b", r) for r in runs), runs
    for folder in ("/data", "/secure"):  # owned by the user: a new volume there is too
        assert any(re.search(rf"install -d .*-o zenform -g zenform {folder}\b", r) for r in runs)
    for r in runs:
        assert not BUILD_TOOLS.search(r), f"build tools in the image: {r}"
    # the wheels are installed from the builder, and not left behind in a layer
    installs = [r for r in runs if "pip install" in r]
    assert installs
    for r in installs:
        assert "--mount=type=bind,from=builder,source=/wheels,target=/wheels" in r
        assert r.count("pip install") == r.count("--no-index") == r.count("--no-cache-dir")
    copies = chain_instr(chain, "COPY")
    assert not any("--from=builder" in c for c in copies)
    assert any(c.split()[-1].rstrip("/") == IMAGE_SCENARIOS for c in copies), copies
    if target == "netem":
        assert any("apt-get install" in r and "iproute2" in r for r in runs)


def test_dockerfile_runtime_has_everything():
    assert pip_installs("runtime") == [
        ["--no-cache-dir", "--no-index", "--find-links=/wheels", "/wheels/*.whl"]
    ]


def test_dockerfile_agent_stage_is_slim():
    installs = pip_installs("agent")
    project = [a for a in installs if any(w.startswith("/wheels/zenform") for w in a)]
    assert len(project) == 1 and "--no-deps" in project[0], installs
    assert not any("/wheels/*.whl" in a for a in installs), "every wheel: not slim"
    names = agent_image_packages()
    heavy = {normalise(d) for d in ("rerun-sdk", "pyarrow", "matplotlib", "scipy")}
    assert not names & heavy, names
    # what zenform requires, less what the agent leaves out, is what it installs
    required = {
        normalise(re.split(r"[<>=!~;\[ ]", r)[0])
        for r in importlib.metadata.requires("zenform") or []
        if "extra ==" not in r
    }
    assert names <= required, f"not a zenform dependency: {names - required}"
    assert {"eclipse-zenoh", "numpy", "msgpack"} <= names


def _copy_sources() -> list[str]:
    sources = []
    for c in chain_instr(dockerfile_stages(), "COPY"):
        if "--from=" in c:
            continue
        args = [a for a in c.split() if not a.startswith("--")]
        sources += args[:-1]
    return sources


def test_dockerfile_copies_what_exists():
    sources = _copy_sources()
    for src in sources:
        assert (ROOT / src).exists(), src
    # the entrypoints compose names are installed on PATH
    installed = {Path(s).name for s in sources if s.startswith("docker/")}
    for make in ALL_DOCS.values():
        for service in make()["services"].values():
            for word in words(service.get("entrypoint"))[:1]:
                if word not in ("zenform", "sh"):
                    assert word in installed, word


def _dockerignore_excludes(path: str, patterns: list[str]) -> bool:
    """Docker's rule: a pattern matches a path or any of its parents; the last match wins."""

    def regex(p: str) -> re.Pattern[str]:
        out = re.escape(p).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*")
        return re.compile(out.replace(r"\*", "[^/]*").replace(r"\?", "[^/]"))

    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for pat in patterns:
        negate = pat.startswith("!")
        rx = regex(pat.lstrip("!"))
        if any(rx.fullmatch(p) for p in prefixes):
            excluded = not negate
    return excluded


def test_dockerignore_keeps_the_build_inputs_and_drops_the_rest():
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    patterns = [s.strip() for s in lines if s.strip() and not s.startswith("#")]
    for src in _copy_sources():
        base = ROOT / src
        files = [base] if base.is_file() else [p for p in base.rglob("*") if p.is_file()]
        for f in files:
            rel = f.relative_to(ROOT).as_posix()
            if "__pycache__" not in rel:
                assert not _dockerignore_excludes(rel, patterns), f"{rel} is ignored"
    for junk in (".venv/bin/python", ".git/HEAD", "runs/x", "tests/test_cli.py"):
        assert _dockerignore_excludes(junk, patterns), junk
    assert _dockerignore_excludes("zenform/__pycache__/cli.cpython-311.pyc", patterns)


def test_entry_points_exist():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["scripts"]["zenform"] == "launch.cli:main"
    for module in ("agent", "worldsim", "leader", "launch"):
        assert (ROOT / module / "__main__.py").is_file(), module


# --- the agent program imports only what the agent image has ----------------


def _dist_closure(names: set[str]) -> set[str]:
    """names and every distribution they require (markers evaluated here, no extras)."""
    from packaging.requirements import Requirement

    seen: set[str] = set()
    todo = [normalise(n) for n in names]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        try:
            reqs = importlib.metadata.requires(name) or []
        except importlib.metadata.PackageNotFoundError:
            continue
        for r in map(Requirement, reqs):
            if r.marker is None or r.marker.evaluate({"extra": ""}):
                todo.append(normalise(r.name))
    return seen


def blocked_modules() -> list[str]:
    """Top-level modules of every installed distribution the agent image lacks."""
    # zenform itself; pip and setuptools come with the python base image
    allowed = _dist_closure(agent_image_packages()) | {"zenform", "pip", "setuptools", "wheel"}
    blocked = set()
    for module, dists in importlib.metadata.packages_distributions().items():
        if module in OWN_PACKAGES or module in sys.stdlib_module_names:
            continue
        if not any(normalise(d) in allowed for d in dists):
            blocked.add(module)
    return sorted(blocked)


# runs `zenform ARGS` with the blocked modules unimportable; prints its modules at exit
_BLOCKING_RUNNER = r"""
import atexit, importlib.abc, json, os, sys
blocked = set(json.loads(os.environ["ZENFORM_BLOCKED"]))
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in blocked:
            sys.stderr.write(f"blocked import: {name}\n")
            raise ModuleNotFoundError(f"No module named {name!r} (not in the agent image)")
        return None
sys.meta_path.insert(0, Block())
@atexit.register
def modules():
    sys.stderr.write("MODULES " + json.dumps(sorted({m.split(".")[0] for m in sys.modules})) + "\n")
from launch.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _blocking_argv(zenform_argv: list[str]) -> list[str]:
    return [sys.executable, "-c", _BLOCKING_RUNNER, *zenform_argv]


def _modules_line(stderr: str) -> set[str]:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("MODULES ")]
    assert lines, stderr[-3000:]
    return set(json.loads(lines[-1][len("MODULES ") :]))


def test_the_blocked_set_is_what_the_agent_image_lacks():
    blocked = set(blocked_modules())
    assert set(HEAVY) <= blocked  # the agent image has none of them: block them
    assert not {"zenoh", "numpy", "msgpack", "tomli_w"} & blocked


def test_agent_program_imports_no_heavy_package(tmp_path):
    """Everything the agent program does short of a bus: the CLI, the scenario,
    the node modules, a --secure config; with the packages the image lacks blocked."""
    from zenform.transport.security import init_secure_dir

    init_secure_dir(tmp_path / "keys", 1, "zenform/demo")
    code = f"""
import argparse
from launch.cli import build_parser
from agent.main import identity
from zenform.nodes.program import node_config
ns = build_parser().parse_args(["agent", {str(PAPER)!r}, "--mode", "client", "--robot", "0",
                                "--secure", {str(tmp_path / "keys")!r}])
node_config(ns, identity(ns))
from zenform.config.scenario import load_scenario
load_scenario(ns.scenario, ns.overrides)
import zenform.nodes.agent, zenform.transport.zenoh_bus, zenoh
"""
    runner = _BLOCKING_RUNNER.replace(
        "from launch.cli import main\nsys.exit(main(sys.argv[1:]))", code
    )
    env = {**os.environ, "ZENFORM_BLOCKED": json.dumps(blocked_modules())}
    proc = subprocess.run(
        [sys.executable, "-c", runner],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "blocked import" not in proc.stderr, proc.stderr[-3000:]
    loaded = _modules_line(proc.stderr)
    assert "zenoh" in loaded and "agent" in loaded  # it did import the agent's modules
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


def test_blocking_works(tmp_path):
    """The runner above fails an import of a blocked package (else it proves nothing)."""
    runner = _BLOCKING_RUNNER.replace("from launch.cli import main", "import matplotlib")
    env = {**os.environ, "ZENFORM_BLOCKED": json.dumps(blocked_modules())}
    proc = subprocess.run(
        [sys.executable, "-c", runner, "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert proc.returncode != 0 and "blocked import: matplotlib" in proc.stderr


# --- the compose commands, run as local processes ----------------------------


class Processes:
    """The containers of a compose file as local processes, each in its own group."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
        self.procs[name] = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        log.close()

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def wait(self, name: str, timeout: float) -> int:
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{name} did not end in {timeout} s:\n{self.log(name)[-3000:]}")

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)


def _wait_port(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    pytest.fail(f"nothing listens on 127.0.0.1:{port}")


def _localise(argv: list[str], port: int, scenario: Path, data: Path, secure: Path | None):
    """A container's argv on this host: the router on loopback, the scenario and
    /data in tmp, --secure at the folder of its volume."""
    out = []
    for w in argv:
        w = re.sub(r"^(tcp|tls)/(0\.0\.0\.0|router):7447$", rf"\1/127.0.0.1:{port}", w)
        if w.startswith(IMAGE_SCENARIOS + "/"):
            w = str(scenario)
        elif w.startswith("/data/"):
            w = str(data / w[len("/data/") :])
        elif w == "/secure" and secure is not None:
            w = str(secure)
        out.append(w)
    return out


def _scenario(tmp: Path, n: int) -> Path:
    path = tmp / "s.toml"
    path.write_text(tomli_w.dumps(small_raw(n=n, duration=3.0, dt=0.05)))
    return path


def _check_results(data: Path, n: int) -> None:
    metrics = json.loads((data / "run" / "metrics.json").read_text())
    assert metrics, metrics
    events = [json.loads(x) for x in (data / "run" / "events.jsonl").read_text().splitlines()]
    assert not [e for e in events if "start_without" in json.dumps(e)], events
    from zenform.law.simulate import Trajectory

    tr = Trajectory.load(data / "run" / "trajectory.npz")
    assert tr.pose.shape[1] == n
    moved = np.hypot(*(tr.pose[-1, :, :2] - tr.pose[0, :, :2]).T)
    assert (moved > 0.05).all(), f"robots moved {moved} m: not every robot had an agent"


@pytest.mark.zenoh
def test_compose_commands_run_a_run_with_claimed_slots(tmp_path):
    """compose.yaml's containers as processes: 2 robots, 3 agent replicas (one
    surplus), every agent with the packages of the agent image only."""
    n, replicas = 2, 3
    doc = base_doc()
    argvs = invocations(doc, tmp_path / "sandbox")
    port, scenario, data = free_tcp_port(), _scenario(tmp_path, n), tmp_path / "data"
    data.mkdir()
    local = {k: _localise(v, port, scenario, data, None) for k, v in argvs.items()}
    run = Processes(tmp_path)
    blocked = {"ZENFORM_BLOCKED": json.dumps(blocked_modules())}
    try:
        run.start("router", [sys.executable, "-m", "launch.cli", *local["router"]])
        _wait_port(port)  # service_healthy
        run.start("worldsim", [sys.executable, "-m", "launch.cli", *local["worldsim"]])
        run.start("leader", [sys.executable, "-m", "launch.cli", *local["leader"]])
        for i in range(replicas):  # service_started: right after worldsim
            run.start(f"agent{i}", _blocking_argv(local["agent"]), blocked)
        rcs = {f"agent{i}": run.wait(f"agent{i}", 120) for i in range(replicas)}
        assert run.wait("worldsim", 60) == 0, run.log("worldsim")[-3000:]
        assert run.wait("leader", 30) == 0, run.log("leader")[-3000:]
    finally:
        run.stop()
    logs = {a: run.log(a) for a in rcs}
    assert all(rc == 0 for rc in rcs.values()), {a: logs[a][-2000:] for a in rcs}
    claimed = sorted(int(m) for t in logs.values() for m in re.findall(r"claimed robot (\d+)", t))
    assert claimed == list(range(n)), logs
    surplus = [a for a, t in logs.items() if "every robot slot of the run is taken" in t]
    assert len(surplus) == replicas - n, logs
    assert len([ln for ln in logs[surplus[0]].splitlines() if ln.startswith("agent:")]) == 1
    for t in logs.values():
        assert "blocked import" not in t, t[-3000:]
        assert not _modules_line(t) & set(HEAVY)
    _check_results(data, n)


@pytest.mark.zenoh
def test_secure_compose_commands_run_with_the_per_identity_keys(tmp_path):
    """compose.secure.yaml's containers as processes, each with --secure at the folder
    secure-init.py filled for its identity (and only that), over TLS on loopback."""
    n = 2
    doc = secure_doc()
    argvs = invocations(doc, tmp_path / "sandbox")
    init = secure_init_parser().parse_args(argvs.pop("secure-init"))
    identities = {"router", "worldsim", "leader"} | {f"agent-{i}" for i in range(n)}
    full, out = _fake_volumes(tmp_path / "secure", identities)
    # the router's certificate must also name 127.0.0.1, where the processes connect here
    proc = _secure_init(
        "--full",
        str(full),
        "--out",
        str(out),
        "--namespace",
        init.namespace,
        "--robots",
        str(n),
        "--host",
        "router",
        "--host",
        "127.0.0.1",
        "--owner",
        f"{os.getuid()}:{os.getgid()}",
    )
    assert proc.returncode == 0, proc.stderr
    port, scenario, data = free_tcp_port(), _scenario(tmp_path, n), tmp_path / "data"
    data.mkdir()
    run = Processes(tmp_path)
    blocked = {"ZENFORM_BLOCKED": json.dumps(blocked_modules())}
    names = ["router", "worldsim", "leader", *(f"agent-{i}" for i in range(n))]
    local = {}
    for name in names:
        ns = parse_cli(argvs[name])
        ident = f"agent-{ns.robot}" if ns.command == "agent" else ns.command
        local[name] = _localise(argvs[name], port, scenario, data, out / ident)
    try:
        run.start("router", [sys.executable, "-m", "launch.cli", *local["router"]])
        _wait_port(port)
        run.start("worldsim", [sys.executable, "-m", "launch.cli", *local["worldsim"]])
        run.start("leader", [sys.executable, "-m", "launch.cli", *local["leader"]])
        for i in range(n):
            run.start(f"agent-{i}", _blocking_argv(local[f"agent-{i}"]), blocked)
        rcs = {f"agent-{i}": run.wait(f"agent-{i}", 120) for i in range(n)}
        assert run.wait("worldsim", 60) == 0, run.log("worldsim")[-3000:]
        assert run.wait("leader", 30) == 0, run.log("leader")[-3000:]
    finally:
        run.stop()
    assert all(rc == 0 for rc in rcs.values()), {a: run.log(a)[-2000:] for a in rcs}
    for a in rcs:
        assert "blocked import" not in run.log(a), run.log(a)[-3000:]
    _check_results(data, n)


# --- docker/README.md ---------------------------------------------------------


def _code_blocks(text: str) -> list[str]:
    return re.findall(r"```sh\n(.*?)```", text, re.S)


def test_readme_says_what_was_not_run():
    text = README.read_text()
    assert "Not run on the development machine" in text
    assert "Not checked, because they need an engine" in text
    assert "docker build -f docker/Dockerfile -t zenform ." in text


def test_readme_commands_in_an_order_that_works():
    blocks = _code_blocks(README.read_text())
    assert blocks
    for block in blocks:
        lines = block.splitlines()
        cps = [i for i, ln in enumerate(lines) if re.search(r"compose .* cp ", ln)]
        downs = [i for i, ln in enumerate(lines) if re.search(r"compose .* down\b", ln)]
        if cps and downs:
            assert max(cps) < min(downs), f"`cp` needs the container `down` removes:\n{block}"
        for ln in lines:
            assert "down -v" not in ln, f"removes the results volume: {ln}"
            if "docker run --rm" in ln and "--out" in ln:
                out = ln.split("--out", 1)[1].split()[0]
                assert out.startswith("/data/") and "-v " in ln, f"lost with the container: {ln}"
            for f in re.findall(r"-f (\S+)", ln):
                assert (ROOT / f).is_file(), ln
            assert "agent-entrypoint" not in ln


def test_readme_on_netem_loss_over_tcp():
    text = " ".join(README.read_text().split())
    assert "netem's `loss` does not lose messages here" in text
    assert "retransmi" in text and "delay" in text
    # no sentence says netem loses (or drops) messages
    for sentence in re.split(r"(?<=[.!?])\s", text):
        if "netem" in sentence and re.search(r"\b(loses|drops) messages\b", sentence):
            pytest.fail(sentence)
