"""The one direction of imports (README, "Layout"): programs → library, never back.

* nothing under zenform/ imports a program package (agent, leader, worldsim,
  launch), neither by import statement nor by a module-name string;
* agent/, leader/ and worldsim/ import only the library (never another program);
* in launch/, only the console-script dispatcher (launch/cli.py) names the
  node programs; the launcher spawns them as `python -m <program>` children;
* exactly one module imports zenoh.
"""

from __future__ import annotations

import ast
import itertools
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROGRAMS = ("agent", "leader", "worldsim", "launch")
_DOTTED = re.compile(rf"^({'|'.join(PROGRAMS)})(\.[A-Za-z_]\w*)+$")
_IMPORTERS = {"import_module", "__import__", "run_module", "find_spec", "import_string"}


def _files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def _top(name: str) -> str:
    return name.split(".")[0]


def _is_program_module(text: str) -> bool:
    """'launch.main' is a program's module; 'worldsim.rrd' or 'leader.pose' are not."""
    if not _DOTTED.match(text):
        return False
    parts = text.split(".")
    return (ROOT.joinpath(*parts).with_suffix(".py")).exists() or ROOT.joinpath(*parts).is_dir()


def program_references(path: Path, root: Path = ROOT) -> Iterator[tuple[int, str, str]]:
    """(line, program, how) for every way `path` reaches a program package."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if _top(a.name) in PROGRAMS:
                    yield node.lineno, _top(a.name), f"import {a.name}"
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if _top(node.module) in PROGRAMS:
                yield node.lineno, _top(node.module), f"from {node.module} import ..."
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if _is_program_module(node.value.strip()):
                yield node.lineno, _top(node.value), f"module-name string {node.value!r}"
        elif isinstance(node, ast.Call):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            first = node.args[0] if node.args else None
            if (
                name in _IMPORTERS
                and isinstance(first, ast.Constant)
                and isinstance(first.value, str)
                and _top(first.value) in PROGRAMS
            ):
                yield node.lineno, _top(first.value), f"{name}({first.value!r})"
        elif isinstance(node, ast.List | ast.Tuple):
            vals = [e.value if isinstance(e, ast.Constant) else None for e in node.elts]
            for a, b in itertools.pairwise(vals):
                if a == "-m" and isinstance(b, str) and _top(b) in PROGRAMS:
                    yield node.lineno, _top(b), f"-m {b}"


def test_the_detector_finds_every_form(tmp_path: Path) -> None:
    """The checks below can fail: each way of reaching a program is caught."""
    f = tmp_path / "m.py"
    f.write_text(
        "import agent\nfrom launch.proc import Child\nimport importlib\n"
        "importlib.import_module('worldsim')\nX = 'leader.main'\n"
        "ARGV = ['python', '-m', 'agent']\nimport zenform.law.control\nY = 'agent-3'\n"
    )
    found = [how for _, _, how in program_references(f)]
    assert found == [
        "import agent",
        "from launch.proc import ...",
        "import_module('worldsim')",
        "module-name string 'leader.main'",
        "-m agent",
    ], found


@pytest.mark.parametrize("path", _files("zenform"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_library_never_reaches_a_program(path: Path) -> None:
    assert list(program_references(path)) == []


@pytest.mark.parametrize(
    "path",
    [p for d in ("agent", "leader", "worldsim") for p in _files(d)],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_a_node_program_imports_only_the_library(path: Path) -> None:
    own = path.relative_to(ROOT).parts[0]
    foreign = [(ln, how) for ln, prog, how in program_references(path) if prog != own]
    assert foreign == []


@pytest.mark.parametrize(
    "path",
    [p for p in _files("launch") if p.name != "cli.py"],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_only_the_dispatcher_imports_node_programs(path: Path) -> None:
    imported = [
        (ln, how)
        for ln, prog, how in program_references(path)
        if prog in ("agent", "leader", "worldsim")
        and not how.startswith("-m ")  # spawning a child is not importing it
    ]
    assert imported == []


def test_the_dispatcher_knows_every_program() -> None:
    from launch.cli import COMMANDS

    assert {"agent", "worldsim", "leader", "run", "agents", "router", "sweep", "secure"} <= set(
        COMMANDS
    )


def test_exactly_one_module_imports_zenoh() -> None:
    importers = []
    for folder in ("zenform", *PROGRAMS):
        for path in _files(folder):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                    if isinstance(node, ast.ImportFrom) and node.level == 0
                    else []
                )
                if any(_top(n) == "zenoh" for n in names):
                    importers.append(str(path.relative_to(ROOT)))
    assert sorted(set(importers)) == ["zenform/transport/zenoh_bus.py"]


def test_importing_the_whole_library_loads_no_program() -> None:
    """At run time too: import every zenform module in a fresh interpreter."""
    mods = [
        ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for p in _files("zenform")
    ]
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {PROGRAMS!r}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("command", ["simulate", "report", "sweep"])
def test_a_job_without_a_network_never_imports_zenoh(command: str) -> None:
    """`zenform simulate`, `report` and `sweep` (whose runs are its children)
    load their modules and parse their flags without Zenoh, whose import is
    14 MB and 0.05–0.1 s of every `zenform simulate`."""
    code = (
        "import sys\n"
        "import launch.cli\n"
        f"launch.cli.build_parser({command!r})  # imports the job's module (launch/cli.py)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'launch')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    loaded = ast.literal_eval(out.stdout)
    assert "zenoh" not in loaded
    assert {"launch.offline", "launch.sweep"} & set(loaded)  # the job's module did load


def test_an_agent_loads_none_of_what_only_other_jobs_use() -> None:
    """An agent's modules, as its program loads them, leave out what only the
    launcher, worldsim and the reports use: each is memory in every one of N
    agent processes (docs/performance.md, "Agents' RSS": zipfile 0.3 MB, numpy.random with OpenSSL
    5.8 MB, matplotlib or rerun many times that)."""
    code = "import sys\nimport agent.main, zenform.nodes.program\nprint(sorted(sys.modules))\n"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    loaded = set(ast.literal_eval(out.stdout))
    assert "zenform.nodes.agent" in loaded  # the agent's own module did load
    unused = ("matplotlib", "rich", "scipy", "rerun", "pyarrow", "zipfile", "numpy.random")
    assert sorted(loaded & set(unused)) == []


def test_make_compiles_every_package_the_project_installs() -> None:
    """`make bytecode` (before demo, simulate, test and bench) compiles the
    packages pyproject.toml installs, the library and every program: a package
    left out would be compiled again at every start where bytecode is not written."""
    import tomllib

    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    installed = sorted(name.rstrip("*") for name in find["packages"]["find"]["include"])
    assert installed == sorted(["zenform", *PROGRAMS])
    make = (ROOT / "Makefile").read_text()
    line = re.search(r"^PACKAGES := (.*)$", make, re.M)
    assert line is not None and sorted(line.group(1).split()) == installed
    assert re.search(
        r"^bytecode: .*\n\t\$\(BIN\)/python -m compileall -q \$\(PACKAGES\)$", make, re.M
    )
    for target in ("demo", "simulate", "test", "bench"):
        assert re.search(rf"^{target}: .*\bbytecode\b", make, re.M), target
