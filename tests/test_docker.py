"""The container files in docker/, checked without a Docker engine.

The compose files are validated against the Compose Specification schema
(shared/schemas/compose-spec.json beside the clone), every container's command
line is run through the entrypoint scripts with a fake `zenform` on PATH and
parsed by the real CLI parser, and the Dockerfile's stages are read for what
the final image contains.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from launch.cli import build_parser
from zenform.config.scenario import load_scenario

yaml = pytest.importorskip("yaml")
jsonschema = pytest.importorskip("jsonschema")

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE = DOCKER / "compose.yaml"
COMPOSE_NETEM = DOCKER / "compose.netem.yaml"
AGENT_ENTRYPOINT = DOCKER / "agent-entrypoint.sh"
NETEM_ENTRYPOINT = DOCKER / "netem-entrypoint.sh"
SCHEMA = ROOT.parent / "shared" / "schemas" / "compose-spec.json"
IMAGE_SCENARIOS = "/opt/zenform/scenarios"
NODE_SERVICES = ("worldsim", "leader", "agent")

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
    assert "${" not in out, f"unsupported interpolation in {value!r}"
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


def base_doc() -> dict[str, Any]:
    return interpolate(load_yaml(COMPOSE))


def merged_doc() -> dict[str, Any]:
    return interpolate(merge(load_yaml(COMPOSE), load_yaml(COMPOSE_NETEM)))


def words(value: str | list[str] | None) -> list[str]:
    if value is None:
        return []
    return shlex.split(value) if isinstance(value, str) else [str(v) for v in value]


def environment(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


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
        self.bin.mkdir()
        self.log = tmp / "argv.log"
        for script in DOCKER.glob("*.sh"):
            self.install(script.name, script.read_text())
        for fake in ("zenform", "tc"):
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

    def zenform_argv(self) -> list[str]:
        calls = [c for c in self.calls() if c[0] == "zenform"]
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


def parse_cli(argv: list[str]) -> Any:
    try:
        return build_parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"`zenform {shlex.join(argv)}` is not a valid invocation (exit {exc.code})")


def repo_path(image_path: Path | str) -> Path:
    s = str(image_path)
    assert s.startswith(IMAGE_SCENARIOS + "/"), f"{s}: scenarios live in {IMAGE_SCENARIOS}"
    return ROOT / "scenarios" / s[len(IMAGE_SCENARIOS) + 1 :]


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


@pytest.mark.parametrize(
    "doc",
    [
        pytest.param(lambda: load_yaml(COMPOSE), id="compose.yaml"),
        pytest.param(lambda: interpolate(load_yaml(COMPOSE)), id="compose.yaml-interpolated"),
        pytest.param(lambda: load_yaml(COMPOSE_NETEM), id="compose.netem.yaml"),
        pytest.param(
            lambda: interpolate(load_yaml(COMPOSE_NETEM)), id="compose.netem-interpolated"
        ),
        pytest.param(merged_doc, id="merged"),
    ],
)
def test_compose_matches_the_compose_spec(validator, doc):
    errors = sorted(validator.iter_errors(doc()), key=lambda e: list(e.absolute_path))
    assert not errors, "\n".join(f"{list(e.absolute_path)}: {e.message}" for e in errors)


def test_compose_shape():
    for path in (COMPOSE, COMPOSE_NETEM):
        assert "version" not in load_yaml(path), f"{path.name}: `version` is obsolete"
    doc = base_doc()
    assert doc.get("name") == "zenform"  # replicas are zenform-agent-<n> wherever it is run from
    assert set(doc["services"]) == {"router", *NODE_SERVICES}
    agent = doc["services"]["agent"]
    # anything fixed per container would stop `--scale agent=15`
    for key in ("container_name", "hostname", "ports"):
        assert key not in agent, f"agent.{key} breaks --scale"
    for service in doc["services"].values():
        assert service["image"].startswith("zenform")
        assert service["build"]["dockerfile"] == "docker/Dockerfile"
        assert (COMPOSE.parent / service["build"]["context"]).resolve() == ROOT
        assert service["build"].get("target") in {s["name"] for s in dockerfile_stages()}
    assert merged_doc()["services"]["agent"]["build"]["target"] == "netem"
    assert "NET_ADMIN" in merged_doc()["services"]["agent"]["cap_add"]


def test_compose_dependencies_and_volume():
    doc = base_doc()
    services = doc["services"]
    for name, service in services.items():
        deps = service.get("depends_on") or {}
        for dep, spec in deps.items() if isinstance(deps, dict) else ((d, {}) for d in deps):
            assert dep in services, f"{name} depends on unknown {dep}"
            if spec.get("condition") == "service_healthy":
                assert "healthcheck" in services[dep], f"{dep} has no healthcheck"
    for service in services.values():
        test = service.get("healthcheck", {}).get("test")
        if test and test[:3] == ["CMD", "python", "-c"]:
            compile(test[3], "healthcheck", "exec")
    assert "runs" in doc["volumes"]
    assert "runs:/data" in services["worldsim"]["volumes"]


# --- compose: every command is a real CLI invocation ------------------------


def _invocations(tmp_path: Path) -> dict[str, list[str]]:
    """service (or netem:service) → the argv the container hands to `zenform`."""
    out = {}
    for label, doc in (("", base_doc()), ("netem:", merged_doc())):
        for name, service in doc["services"].items():
            if label and name != "agent":
                continue
            run_dir = tmp_path / f"{label.rstrip(':') or 'base'}-{name}"
            run_dir.mkdir()
            sandbox, proc = container_argv(
                service, run_dir, {"ZENFORM_AGENT_NAME": "zenform-agent-3"}
            )
            assert proc.returncode == 0, f"{label}{name}: {proc.stderr}"
            out[label + name] = sandbox.zenform_argv()
    return out


def test_every_container_command_is_a_valid_cli_invocation(tmp_path):
    invocations = _invocations(tmp_path)
    assert set(invocations) == {"router", "worldsim", "leader", "agent", "netem:agent"}
    for label, argv in invocations.items():
        ns = parse_cli(argv)
        assert ns.command == label.split(":")[-1], argv
        if ns.command != "router":
            scenario = repo_path(ns.scenario)
            assert scenario.is_file(), f"{label}: {ns.scenario} → {scenario} does not exist"
            assert load_scenario(scenario, ns.overrides).n_robots > 0


def test_the_nodes_form_one_run(tmp_path):
    invocations = _invocations(tmp_path)
    parsed = {k: parse_cli(v) for k, v in invocations.items()}
    router = parsed.pop("router")
    ports = {int(e.rsplit(":", 1)[1]) for e in router.listen if e.startswith("tcp/0.0.0.0:")}
    assert ports, f"router must listen on all interfaces: {router.listen}"
    nodes = list(parsed.values())
    assert len({str(n.scenario) for n in nodes}) == 1, "one scenario for every process"
    assert len({n.namespace for n in nodes}) == 1, "one namespace for every process"
    for ns in nodes:
        assert ns.mode == "client" and ns.connect, ns
        for endpoint in ns.connect:
            m = re.fullmatch(r"tcp/([\w.-]+):(\d+)", endpoint)
            assert m and m[1] == "router" and int(m[2]) in ports, endpoint
    world = parsed["worldsim"]
    assert world.run_mode == "realtime" and world.congestion == "drop"
    # batched as `zenform run` is in realtime, so latencies compare with the README's
    assert all(n.batch for n in nodes)
    assert str(world.out).startswith("/data/"), "results go to the `runs` volume at /data"
    assert parsed["agent"].robot == 2 and parsed["netem:agent"].robot == 2  # zenform-agent-3


def test_scale_matches_the_scenario():
    n = load_scenario(ROOT / "scenarios" / "paper.toml").n_robots
    texts = [p.read_text() for p in (COMPOSE, COMPOSE_NETEM, DOCKER / "README.md")]
    scales = {int(x) for t in texts for x in re.findall(r"--scale agent=(\d+)", t)}
    assert scales == {n}, f"--scale agent={scales}, the scenario has {n} robots"


# --- the entrypoint scripts ---------------------------------------------------


@pytest.mark.parametrize("script", [AGENT_ENTRYPOINT, NETEM_ENTRYPOINT], ids=lambda p: p.name)
def test_scripts_are_posix_sh(script):
    assert script.read_text().startswith("#!/bin/sh\n")
    subprocess.run(["sh", "-n", str(script)], check=True, timeout=10)


def robot_from_name(name: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["sh", "-c", '. "$1"; robot_from_name "$2"', "sh", str(AGENT_ENTRYPOINT), name],
        env={**os.environ, "AGENT_ENTRYPOINT_SOURCED": "1"},
        capture_output=True,
        text=True,
        timeout=10,
    )


@pytest.mark.parametrize(
    ("name", "robot"),
    [
        ("zenform-agent-7", 6),
        ("demo_agent_12", 11),
        ("zenform-agent-1", 0),
        ("zenform-agent-15", 14),
        ("zenform-agent-7.zenform_default", 6),  # the reverse DNS answer
        ("my-project-agent-2", 1),
    ],
)
def test_robot_id_from_replica_name(name, robot):
    proc = robot_from_name(name)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == f"{robot}\n"


@pytest.mark.parametrize(
    "name", ["garbage", "", "3f2a9c81d0e7", "zenform-agent-0", "zenform-agent-07", "agent-1x", "-4"]
)
def test_robot_id_rejects_other_names(name):
    proc = robot_from_name(name)
    assert proc.returncode != 0 and proc.stdout == ""


def _fake_host(sandbox: Sandbox, hostname: str, getent_answer: str | None) -> None:
    sandbox.install(
        "hostname",
        f'#!/bin/sh\nif [ "${{1:-}}" = -i ]; then echo 172.18.0.9; else echo {hostname}; fi\n',
    )
    answer = f"echo '{getent_answer}'" if getent_answer else "exit 2"
    sandbox.install("getent", f"#!/bin/sh\n{answer}\n")


@pytest.mark.parametrize(
    ("hostname", "getent", "robot"),
    [
        ("zenform-agent-7", None, 6),  # no reverse DNS: the hostname itself
        ("3f2a9c81d0e7", "172.18.0.9      zenform-agent-3.zenform_default", 2),  # compose
        ("demo_agent_12", None, 11),
    ],
)
def test_agent_entrypoint_derives_the_robot(tmp_path, hostname, getent, robot):
    sandbox = Sandbox(tmp_path)
    _fake_host(sandbox, hostname, getent)
    proc = sandbox.run(["agent-entrypoint.sh", "s.toml", "--mode", "client"])
    assert proc.returncode == 0, proc.stderr
    assert sandbox.zenform_argv() == ["agent", "s.toml", "--mode", "client", "--robot", str(robot)]


def test_agent_entrypoint_fails_on_an_unknown_name(tmp_path):
    sandbox = Sandbox(tmp_path)
    _fake_host(sandbox, "3f2a9c81d0e7", None)
    proc = sandbox.run(["agent-entrypoint.sh", "s.toml"])
    assert proc.returncode == 2 and "ROBOT" in proc.stderr
    assert sandbox.calls() == []


def test_agent_entrypoint_robot_override(tmp_path):
    sandbox = Sandbox(tmp_path)
    _fake_host(sandbox, "garbage", None)
    proc = sandbox.run(["agent-entrypoint.sh", "s.toml"], {"ROBOT": "4"})
    assert proc.returncode == 0, proc.stderr
    assert sandbox.zenform_argv() == ["agent", "s.toml", "--robot", "4"]


def test_netem_entrypoint_shapes_then_starts_the_agent(tmp_path):
    agent = merged_doc()["services"]["agent"]
    sandbox, proc = container_argv(agent, tmp_path, {"ZENFORM_AGENT_NAME": "zenform-agent-7"})
    assert proc.returncode == 0, proc.stderr
    calls = sandbox.calls()
    assert calls[0] == [
        "tc", "qdisc", "add", "dev", "eth0", "root", "netem",
        "delay", "50ms", "10ms", "loss", "0%",
    ]  # fmt: skip
    assert calls[-1][:2] == ["zenform", "agent"] and calls[-1][-2:] == ["--robot", "6"]
    # the variables compose is run with reach tc
    env = {"NETEM_DELAY": "120ms", "NETEM_JITTER": "5ms", "NETEM_LOSS": "2%"}
    agent = interpolate(merge(load_yaml(COMPOSE), load_yaml(COMPOSE_NETEM)), env)["services"]
    (tmp_path / "set").mkdir()
    sandbox, proc = container_argv(agent["agent"], tmp_path / "set", {"ROBOT": "0"})
    assert proc.returncode == 0, proc.stderr
    assert sandbox.calls()[0][-4:] == ["120ms", "5ms", "loss", "2%"]


def test_netem_entrypoint_stops_when_tc_fails(tmp_path):
    agent = merged_doc()["services"]["agent"]
    sandbox, proc = container_argv(agent, tmp_path, {"ROBOT": "0", "FAKE_TC_RC": "1"})
    assert proc.returncode == 1 and "NET_ADMIN" in proc.stderr
    assert [c[0] for c in sandbox.calls()] == ["tc"]


# --- the Dockerfile -----------------------------------------------------------


def test_dockerfile_builder_makes_wheels():
    builder = dockerfile_stages()[0]
    # an exact tag: a rebuild gets the same Python and Debian release
    assert re.fullmatch(r"python:3\.11\.\d+-slim-bookworm", builder["from"])
    runs = [rest for instr, rest in builder["instr"] if instr == "RUN"]
    assert any(re.search(r"pip wheel \. (-w|--wheel-dir) /wheels", r) for r in runs), runs


@pytest.mark.parametrize("target", [None, "netem"], ids=["default", "netem"])
def test_dockerfile_image(target):
    chain = stage_chain(target)
    assert re.fullmatch(r"python:3\.\d+\.\d+-slim-\w+", chain[0]["from"]), chain[0]["from"]
    assert all(s["name"] != "builder" for s in chain), "the builder is not part of the image"
    users = chain_instr(chain, "USER")
    assert users and users[-1].split(":")[0] not in {"root", "0"}, users
    assert dockerfile_json("ENTRYPOINT", target) == ["zenform"]
    assert dockerfile_json("CMD", target) == ["--help"]
    assert chain_instr(chain, "WORKDIR")[-1] == "/home/zenform"
    runs = chain_instr(chain, "RUN")
    assert any(re.search(r"useradd .*--uid 10001\b.* zenform\b", r) for r in runs), runs
    for r in runs:
        assert not BUILD_TOOLS.search(r), f"build tools in the image: {r}"
    # the wheels are installed, and not left behind in a layer
    (install,) = [r for r in runs if "pip install" in r]
    assert "--no-cache-dir" in install and "/wheels/*.whl" in install
    copies = chain_instr(chain, "COPY")
    copied_wheels = any("--from=builder" in c and "/wheels" in c for c in copies)
    if copied_wheels:
        assert "rm -rf /wheels" in install
    else:
        assert "--mount=type=bind,from=builder,source=/wheels,target=/wheels" in install
    assert any(c.split()[-1].rstrip("/") == IMAGE_SCENARIOS for c in copies), copies
    if target == "netem":
        assert any("apt-get install" in r and "iproute2" in r for r in runs)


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
    doc = merged_doc()
    for service in (*base_doc()["services"].values(), *doc["services"].values()):
        for word in words(service.get("entrypoint")):
            if word.endswith(".sh"):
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


def test_readme_says_it_was_not_run_here():
    text = (DOCKER / "README.md").read_text()
    assert "Not run on the development machine" in text
    assert "docker build -f docker/Dockerfile -t zenform ." in text
