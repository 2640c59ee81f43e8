"""The launcher: `zenform run`, `zenform agents` and `zenform router`.

`run` starts an embedded Zenoh router in this process, then worldsim, the
leader and one process per agent, each in its own process group; it shows
live figures from worldsim's status messages and stops everything by pid
group at the end or on Ctrl-C (worldsim first, so it writes what it has).

One scenario file: `run` and `agents` hand their children the resolved
scenario (`write_scenario`: the --set overrides applied, the random start
poses drawn), not the source and its --set. The children then load the same
scenario bit for bit, and none of them draws the start poses again: that draw
imports numpy.random, and with it OpenSSL, 5.8 MB of every agent's RSS
(docs/performance.md, "Agents' RSS"). `run` writes it as the results' scenario.toml, which worldsim
writes again at its start and end with the same text.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from launch.proc import (
    NODE_NICE,
    OWN_SESSION_ENV,
    Child,
    child_env,
    in_own_session,
    may_take_nice,
    python_module,
    raise_priority,
    run_in_own_session,
    stop_children,
)
from zenform.config.args import add_scenario_args, seconds
from zenform.config.errors import ScenarioError, fmt
from zenform.config.scenario import load_scenario, write_scenario
from zenform.config.settings import RunSettings
from zenform.console import console, error, metrics_table, progress_bar, warn_all
from zenform.experiments.faults import process_schedule
from zenform.nodes.program import (
    add_run_settings_args,
    add_secure_arg,
    parse_robots,
    settings_from_args,
    stop_on_signals,
)
from zenform.outputs.executables import rerun_executable
from zenform.outputs.provenance import PROVENANCE_WRITTEN_ENV
from zenform.outputs.results import dropped_summary, prepare_out

if TYPE_CHECKING:  # imported where used: cryptography only for --secure
    from zenform.transport.security import SecureLayout


def _add_zenoh_config(p: argparse.ArgumentParser) -> None:
    """-c/--config FILE and --cfg KEY:VALUE, with zenoh-python's meanings."""
    p.add_argument(
        "-c",
        "--config",
        dest="config",
        default=None,
        metavar="FILE",
        help="a Zenoh JSON5 config file, handed to every process",
    )
    p.add_argument(
        "--cfg",
        dest="cfg",
        action="append",
        default=[],
        metavar="KEY:VALUE",
        help="a Zenoh config change for every process, e.g. "
        "--cfg='transport/unicast/max_links:2' (repeatable)",
    )


def _add_common(
    p: argparse.ArgumentParser, namespace: str = "default zenform/run-<random>"
) -> None:
    add_scenario_args(p)
    p.add_argument("--namespace", default=None, help=f"key prefix of the run ({namespace})")
    _add_zenoh_config(p)


def add_run_args(p: argparse.ArgumentParser) -> None:
    _add_common(p, "default: with --secure, the dir's; else zenform/run-<random>")
    p.add_argument("--out", type=Path, default=Path("runs/run"), help="result folder")
    add_force_arg(p)
    add_run_settings_args(p)
    p.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="router endpoint(s) (default tcp/127.0.0.1:<free port>)",
    )
    add_allow_open_arg(p)
    p.add_argument("--robots", default=None, help="agents to start here, e.g. 0-7 (default all)")
    p.add_argument("--viewer", action="store_true", help="spawn the rerun viewer live")
    add_secure_arg(p)
    p.add_argument("--no-rerun", action="store_true", help="do not record run.rrd")
    p.add_argument("--no-report", action="store_true", help="skip report.png")
    p.add_argument(
        "--mcap",
        action="store_true",
        help="also write run.mcap: every message of the run as JSON (Foxglove, mcap CLI)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_nice_arg(p)
    p.add_argument(
        "--transport",
        choices=["zenoh", "memory"],
        default="zenoh",
        help="zenoh: one process per node (default); memory: the same nodes in this one "
        "process over the in-memory bus (deterministic, for fast lockstep sweeps)",
    )

    p.add_argument(
        "--batch",
        dest="batch",
        action="store_true",
        default=None,
        help="let Zenoh batch messages (default in realtime)",
    )
    p.add_argument(
        "--no-batch",
        dest="batch",
        action="store_false",
        help="send every message at once (default in lockstep)",
    )


ROUTER_LISTEN = "tcp/127.0.0.1:7447"  # loopback: a router reachable from elsewhere is asked for


# Agent processes one host starts (`zenform run`, `zenform agents`): each is a Python
# process of tens of MB with its own Zenoh session; more belong on other hosts.
MAX_AGENT_PROCESSES = 200


def check_agent_count(robots: str | None, n: int) -> None:
    if n > MAX_AGENT_PROCESSES:
        raise ScenarioError(
            f"--robots {fmt(robots or 'all')}: {n} agent processes; expected at most "
            f"{MAX_AGENT_PROCESSES} on one host (start the rest with zenform agents on "
            "other hosts, or use --transport memory)"
        )


def add_allow_open_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-open",
        action="store_true",
        help="let --listen use a non-loopback address without --secure: no authentication, "
        "anyone who reaches the port can join the run and command its robots",
    )


def is_loopback(endpoint: str) -> bool:
    """True if a Zenoh endpoint (tcp/HOST:PORT, tls/[::1]:PORT, unixsock-stream/PATH)
    is reachable only from this host."""
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    addr = rest.split("#", 1)[0].split("?", 1)[0]
    host = addr.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name (or 0.0.0.0's kin) may be reachable from anywhere


def check_listen(listen: list[str], secure: object, allow_open: bool) -> None:
    """Refuse an unauthenticated router reachable from other hosts unless --allow-open;
    with it, warn. A --secure run (mTLS + ACL) may listen anywhere."""
    for e in listen:  # the form first: "garbage" is no address, loopback or not
        if not re.fullmatch(r"[A-Za-z0-9+-]+/\S+", e):
            raise ScenarioError(
                f"--listen {fmt(e)}: expected a Zenoh endpoint <protocol>/<address>, "
                "e.g. tcp/127.0.0.1:7447"
            )
    exposed = [e for e in listen if not is_loopback(e)]
    if not exposed or secure is not None:
        return
    if not allow_open:
        raise ScenarioError(
            f"--listen {fmt(exposed[0])}: not a loopback address, and without --secure anyone "
            "who reaches it can join the run; expected tcp/127.0.0.1:PORT, --secure DIR, "
            "or --allow-open to listen unauthenticated"
        )
    error(
        f"--listen {fmt(exposed[0])}: listening beyond this host with no authentication "
        "(--allow-open): anyone who reaches the port can join the run and command its robots",
        label="warning",
    )


def check_secure_robots(where: Path, n_secured: int, robots: list[int]) -> None:
    """Refuse, before any process starts, robots the secure dir has no identity
    for: their agents would each be refused by the ACL one after the other."""
    beyond = [i for i in robots if i >= n_secured]
    if beyond:
        raise ScenarioError(
            f"--secure {fmt(str(where))}: made for {n_secured} robots (agent-0 to "
            f"agent-{n_secured - 1}), and this starts robot {beyond[0]}; expected a secure "
            f"dir for at least {max(robots) + 1} robots (zenform secure init --robots N)"
        )


def load_secure(ns: argparse.Namespace, robots: list[int]) -> SecureLayout:
    """--secure DIR's layout, checked before any process starts: its robots,
    and the run's namespace, which becomes the dir's (its ACL is written for
    that one: under another the router would deny every key in silence, and
    the agents would wait out their timeout)."""
    from zenform.transport.security import SecureLayout

    layout = SecureLayout.load(ns.secure)
    if ns.namespace and ns.namespace != layout.namespace:
        raise ScenarioError(
            f"--namespace {fmt(ns.namespace)}: not the namespace of --secure "
            f"{fmt(str(ns.secure))}, {fmt(layout.namespace)} (its ACL allows no other); "
            f"expected --namespace {layout.namespace}, or none"
        )
    ns.namespace = layout.namespace
    check_secure_robots(ns.secure, layout.n_robots, robots)
    return layout


def add_agents_args(p: argparse.ArgumentParser) -> None:
    _add_common(p, "required: the namespace of the run to join; with --secure, the dir's")
    p.add_argument(
        "-e",
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="the run's router, e.g. tcp/HOST:7447",
    )
    p.add_argument("--robots", required=True, help="robot ids to run here, e.g. 8-14")
    p.add_argument("--log-dir", type=Path, default=None, help="per-agent logs")
    p.add_argument(
        "--ready-timeout",
        type=seconds,
        default=60.0,
        help="each agent gives up if the router or worldsim does not answer within this many s",
    )
    p.add_argument(
        "--run-mode",
        dest="run_mode",
        choices=["lockstep", "realtime"],
        default="lockstep",
        help="the run's clock (as given to zenform run): it picks the same Zenoh "
        "congestion control and batching, so a lost host never blocks the router",
    )
    add_nice_arg(p)
    add_secure_arg(p)


def add_router_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint(s), default {ROUTER_LISTEN} (loopback: see --allow-open)",
    )
    _add_zenoh_config(p)
    add_secure_arg(p)
    add_allow_open_arg(p)


def _nice(text: str) -> int:
    try:
        nice = int(text)
    except ValueError:
        nice = None
    if nice is None or not -20 <= nice <= 19:
        raise argparse.ArgumentTypeError(f"{fmt(text)}: expected an integer from -20 to 19")
    return nice


def add_nice_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--nice",
        type=_nice,
        default=NODE_NICE,
        metavar="N",
        help=f"the node processes' priority in realtime runs, and run's own with its "
        f"router (default {NODE_NICE}: ahead of the machine's other work, as robot "
        "controllers run; needs CAP_SYS_NICE or an RLIMIT_NICE, else they run as the "
        "launcher does; 0: as the launcher)",
    )


def warn_priority(children: list[Child]) -> None:
    """Say once if the children could not take the priority they asked for (also
    under --quiet, which hides the progress bar, not what changes the results)."""
    asked = [c for c in children if c.nice]
    if asked and not all(c.priority_taken() for c in asked):
        print(
            f"zenform: not every node process runs at --nice {asked[0].nice} (it needs "
            "CAP_SYS_NICE or an RLIMIT_NICE): other work on this machine delays their ticks",
            file=sys.stderr,
        )


def add_force_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--force",
        action="store_true",
        help="clear a non-empty --out folder first (refused without it: stale results)",
    )


def check_namespace(namespace: str) -> None:
    """A ScenarioError naming --namespace if it is no valid key prefix (wire.Keys' rule)."""
    from zenform.transport.wire import Keys

    try:
        Keys(namespace)
    except ValueError:
        raise ScenarioError(
            f"--namespace {fmt(namespace)}: expected non-empty chunks of [A-Za-z0-9_.-] "
            "joined by /, no wildcards * $ ? #"
        ) from None


def open_listening(config: Any, listen: list[str]) -> Any:
    """The router's bus; an endpoint it cannot listen on is a ScenarioError naming --listen."""
    from zenform.transport.zenoh_bus import OpenError, open_bus

    try:
        return open_bus(config)
    except OpenError as exc:
        # zenoh's message ends in Rust source paths; the OS reason is what the user needs
        m = re.search(r"([A-Z][^\[\]:]*?) \(os error \d+\)", str(exc))
        reason = m.group(1) if m else str(exc).split(" at ")[0]
        raise ScenarioError(
            f"--listen {fmt(' '.join(listen))}: cannot listen there ({reason}); "
            "expected a free port on a local address, e.g. tcp/127.0.0.1:7447"
        ) from None


def _client_endpoint(listen: str) -> str:
    """Where a local child connects for a router listening on `listen`."""
    return listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


def _node_args(
    ns: argparse.Namespace,
    scenario: Path,
    namespace: str,
    connect: list[str],
    congestion: str = "block",
    batch: bool = False,
) -> list[str]:
    """A child's flags; `scenario`: the resolved scenario (`write_scenario`), which
    holds ns.overrides already, so no --set is passed on."""
    args = [str(scenario), "--namespace", namespace, "--mode", "client"]
    args += ["--congestion", congestion, "--no-multicast-scouting"]
    if batch:
        args.append("--batch")

    for e in connect:
        args += ["--connect", e]
    if ns.config:
        args += ["--config", str(ns.config)]
    for item in ns.cfg:
        args += ["--cfg", item]
    if getattr(ns, "secure", None) is not None:
        args += ["--secure", str(ns.secure)]
    return args


def _rerun_args(enabled: bool, rec_id: str, part: Path, url: str | None) -> list[str]:
    if not enabled:
        return []
    args = ["--rerun-id", rec_id, "--rerun-save", str(part)]
    return [*args, "--rerun-connect", url] if url else args


def _settings_args(settings: RunSettings) -> list[str]:
    """The run's settings as worldsim's flags; worldsim hands them to every process."""
    args = ["--run-mode", settings.mode, "--speed", repr(settings.speed)]
    args += ["--watchdog", repr(settings.watchdog), "--step-timeout", repr(settings.step_timeout)]
    args += ["--start-timeout", repr(settings.start_timeout)]
    if settings.control_rate is not None:
        args += ["--control-rate", repr(settings.control_rate)]
    if settings.gather:
        args += ["--gather", repr(settings.gather)]
    return args


def merge_rrd(parts: list[Path], out: Path) -> bool:
    """Merge the processes' .rrd parts (one recording id) into out with rerun's CLI."""
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not parts:
        return False
    exe = rerun_executable()
    if exe is None:
        return False
    try:
        subprocess.run(
            [exe, "rrd", "merge", *map(str, parts), "-o", str(out)],
            check=True,
            capture_output=True,
            timeout=120,
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return True


def unused_settings(settings: RunSettings) -> list[str]:
    """Warnings for the flags set away from their defaults that this run's mode
    does not use: they are recorded in latency.json, so they must not pass for
    settings that acted. (Lockstep goes as fast as its slowest node and waits
    for every pose; realtime waits for nobody. The watchdog acts in both, in
    steps of simulation time in lockstep: zenform/nodes/world/watchdog.py.)"""
    d, said = RunSettings(), []
    unused = {
        "lockstep": (("speed", "a lockstep run has no speed: it goes as fast as its nodes"),
                     ("gather", "lockstep agents wait for every pose of the step")),
        "realtime": (("step_timeout", "a realtime run waits for no step (--watchdog)"),),
    }  # fmt: skip
    for field, why in unused[settings.mode]:
        value = getattr(settings, field)
        if value != getattr(d, field):
            said.append(f"--{field.replace('_', '-')} {value:g}: {why}; it does nothing here")
    return said


def run(ns: argparse.Namespace) -> int:
    from zenform.experiments.faults import fault_report
    from zenform.transport.wire import Control, Keys, encode, safe_decode, with_token
    from zenform.transport.zenoh_bus import free_tcp_port, make_config, parse_cfg

    sc = load_scenario(ns.scenario, ns.overrides)  # fail here, not in N children
    settings = settings_from_args(ns)  # likewise: every flag checked before a child starts
    warn_all(sc.warnings)
    warn_all(unused_settings(settings))
    if ns.transport == "memory":
        # what only a run of processes over Zenoh does: refused, never silently ignored
        given = {
            "--mcap": ns.mcap,
            "--viewer": ns.viewer,
            "--robots": ns.robots,
            "--secure": ns.secure,
            "--listen": ns.listen,
            "--allow-open": ns.allow_open,
            "--config": ns.config,
            "--cfg": ns.cfg,
        }
        for flag, value in given.items():
            if value:
                raise ScenarioError(
                    f"{flag}: only a run of processes over Zenoh has it; expected "
                    "--transport zenoh (the default), or no such flag with --transport memory"
                )
        return _run_in_memory(ns, sc)
    robots = parse_robots(ns.robots, sc.n_robots) if ns.robots else list(range(sc.n_robots))
    check_agent_count(ns.robots, len(robots))
    if settings.mode == "realtime" and ns.nice and may_take_nice(ns.nice):
        # the router in this process routes every message: it runs at the nodes'
        # priority, in a session of its own (launch.proc.run_in_own_session)
        argv = getattr(ns, "argv", None)
        if not in_own_session() and argv is not None and not os.environ.get(OWN_SESSION_ENV):
            return run_in_own_session(argv, ns.nice)
        if in_own_session():
            raise_priority(ns.nice)

    secure = None
    if ns.secure is not None:
        from zenform.transport.security import secure_overrides

        secure = load_secure(ns, robots)
    namespace = ns.namespace or f"zenform/run-{uuid.uuid4().hex[:8]}"
    check_namespace(namespace)
    keys = Keys(namespace)
    proto = "tls" if secure else "tcp"
    listen = ns.listen or [f"{proto}/127.0.0.1:{free_tcp_port()}"]
    check_listen(listen, secure, ns.allow_open)
    out: Path = ns.out
    prepare_out(out, ns.force, scenario=ns.scenario)  # the last check: --force clears it
    extra: dict[str, Any] = {"scouting/delay": 0}
    if secure is not None:
        extra.update(secure_overrides(secure, "router", "router"))
    extra.update(parse_cfg(ns.cfg))
    config = make_config(
        "router", listen=listen, config_file=ns.config, multicast=False, extra=extra
    )
    router = open_listening(config, listen)  # a failure leaves --out empty, ready for a retry
    # every child loads this one file ("One scenario file" above)
    resolved = write_scenario(sc, out / "scenario.toml")
    _provenance(out, ns)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    connect = [_client_endpoint(listen[0])]
    stop = stop_on_signals()

    viewer_url = None
    if ns.viewer:
        from zenform.outputs.rerun_log import spawn_viewer

        viewer_url, why = spawn_viewer()
        if viewer_url is None:  # the run is what matters: it goes on, and says so
            warn_all([f"--viewer: {why}; the run goes on without a live view"])
    rec_id = uuid.uuid4().hex
    use_rerun = not ns.no_rerun
    parts_dir = out / "rrd-parts"
    if use_rerun:
        parts_dir.mkdir(exist_ok=True)
    # lockstep must lose nothing; realtime streams drop the stale rather than wait
    congestion = "block" if ns.run_mode == "lockstep" else "drop"
    batch = ns.batch if ns.batch is not None else ns.run_mode == "realtime"
    common = _node_args(ns, resolved, namespace, connect, congestion, batch)
    # only worldsim may start, stop or report on the run: its control messages carry
    # this token and every other process drops those without it (zenform/transport/wire.py)
    run_token = uuid.uuid4().hex
    common += ["--run-token", run_token]

    world_args = [
        *common,
        "--out",
        str(out),
        *_settings_args(settings),
    ]
    if ns.no_report:
        world_args.append("--no-report")
    world_args += _rerun_args(use_rerun, rec_id, parts_dir / "worldsim.rrd", viewer_url)

    status: dict[str, Any] = {}
    lock = threading.Lock()

    def on_status(key: str, payload: bytes) -> None:
        msg = safe_decode(payload, Control, key)
        if msg is None or msg.command != "status" or msg.params.get("run_token") != run_token:
            return
        # the progress display does arithmetic on these: numbers only, finite
        good = {
            k: v
            for k, v in msg.params.items()
            if k != "run_token"
            and not isinstance(v, bool)
            and isinstance(v, int | float)
            and math.isfinite(v)
        }
        with lock:
            status.update(good)

    sub = router.subscribe(keys.status(), on_status)
    recorder = mcap_sub = None
    if ns.mcap:
        from zenform.outputs.mcap import McapRecorder

        # the router is in this process: its subscriber hears every message of the run
        recorder = McapRecorder(out / "run.mcap", keys)
        mcap_sub = router.subscribe(keys.everything(), recorder.on_sample)
    children: list[Child] = []
    nice = ns.nice if settings.mode == "realtime" else 0  # lockstep waits, whatever the load
    try:
        world = Child(
            "worldsim",
            python_module("worldsim", world_args),
            logs / "worldsim.log",
            # this launcher wrote the folder's provenance.json (worldsim alone writes it)
            env={**child_env(), PROVENANCE_WRITTEN_ENV: "1"},
            nice=nice,
        )
        children.append(world)
        leader_args = [
            *common,
            *_rerun_args(use_rerun, rec_id, parts_dir / "leader.rrd", viewer_url),
        ]
        argv = python_module("leader", leader_args)
        children.append(Child("leader", argv, logs / "leader.log", nice=nice))
        for i in robots:
            # agents stream their series to worldsim, which logs them: no rerun
            # (and its pyarrow) in every agent process; `--rerun-*` on an agent adds it
            argv = python_module("agent", [*common, "--robot", str(i)])
            children.append(Child(f"agent-{i}", argv, logs / f"agent-{i}.log", nice=nice))
        warn_priority(children)
        with open(out / "pids.json", "w") as f:
            json.dump({c.name: c.pid for c in children}, f)
        argvs = {c.name: c.argv for c in children}

        def report_fault(index: int, edge: str, skipped: bool) -> None:
            msg = fault_report(index, edge, skipped)
            params = with_token(msg.params, run_token)
            router.publish(keys.control(), encode(Control(command=msg.command, params=params)))

        faults = FaultRunner(
            sc.faults,
            sc.dt,
            sc.n_steps,
            children,
            argvs,
            logs,
            out / "pids.json",
            report=report_fault,
        )
        warn_all(faults.not_here())
        deaths = DeathWatch(children, faults.killed)
        interrupted = _watch(
            world,
            stop,
            status,
            lock,
            sc.n_steps,
            ns.quiet,
            progress_bar,
            faults.tick,
            deaths.check,
        )
        deaths.check()  # worldsim's own end, before the stop below signals everyone
    finally:
        sub.close()
        if any(c.alive() for c in children):
            # worldsim first: it stops the run and writes what was recorded
            world_child = children[0] if children else None
            if world_child is not None and world_child.alive():
                world_child.signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    world_child.proc.wait(timeout=30)
            stop_children(children)
        if mcap_sub is not None:
            mcap_sub.close()
        if recorder is not None:
            recorder.close()
        router.close()
    if use_rerun:
        merged = merge_rrd(sorted(parts_dir.glob("*.rrd")), out / "run.rrd")
        if merged:
            shutil.rmtree(parts_dir, ignore_errors=True)
    # --out was empty when the run began (prepare_out), so a metrics.json is this run's
    metrics_path = out / "metrics.json"
    if not metrics_path.exists():
        error(
            f"results are missing: no metrics.json in {out} "
            f"({'interrupted' if interrupted else 'worldsim wrote none'}); see {logs}"
        )
        return 130 if interrupted else 1
    metrics = json.loads(metrics_path.read_text())
    agents = f"{len(robots)} agent{'s' if len(robots) != 1 else ''}"
    title = f"{sc.name}: {agents}, {ns.run_mode}" + (" (interrupted)" if interrupted else "")
    console.print(metrics_table(metrics, title))
    say_results(out)
    twice = metrics.get("duplicated_robots") or []
    if twice:  # the run's robots fought over by two agents each: say which
        error(
            f"robot {', '.join(map(str, twice))}: commanded twice for one step, by two "
            "agents for one robot (start an outside agent's robot with --robots leaving "
            "it out); this run's results are not the formation's",
            label="warning",
        )
    if deaths.died:
        error(f"{', '.join(deaths.died)} died during the run: its results may be incomplete")
    return 130 if interrupted else (1 if deaths.died else 0)


def say_results(out: Path) -> None:
    """After a run's table: where its results are, then what was dropped (a warning)."""
    console.print(results_line(out))
    line = dropped_line(out / "latency.json")
    if line:
        error(line, label="warning")


def results_line(out: Path) -> str:
    """Where the results are, naming only the files this run wrote (--no-report
    and --no-rerun leave theirs out)."""
    files = [f for f in ("report.png", "run.rrd", "latency.json") if (out / f).exists()]
    line = f"results in [bold]{out}[/bold]"
    if not files:
        return line
    rerun = rerun_executable() or "rerun"  # the venv's: on PATH only in an activated venv
    opener = f"; open the recording with: {rerun} {out / 'run.rrd'}" if "run.rrd" in files else ""
    return f"{line} ({', '.join(files)}{opener})"


def dropped_line(latency_path: Path) -> str | None:
    """dropped_summary (zenform/outputs/results.py) of a run's latency.json, None
    if it has none or dropped nothing."""
    try:
        lat = json.loads(latency_path.read_text())
    except (OSError, ValueError):
        return None
    return dropped_summary(lat) if isinstance(lat, dict) else None


def log_tail(path: Path | None, n: int = 10) -> list[str]:
    """The last n lines of a child's log (its stdout and stderr)."""
    if path is None or not path.exists():
        return []
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 64 * 1024))  # a long log: only its end
        lines = f.read().decode("utf-8", "replace").splitlines()
    return lines[-n:]


def _signame(sig: int) -> str:
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


class DeathWatch:
    """Reports each child that ends on its own during a run: worldsim ending
    with an error, or any other child failing; not the ones a fault killed."""

    def __init__(self, children: list[Child], killed: set[int]) -> None:
        self.children, self.killed = children, killed
        self.seen: set[int] = set()
        self.died: list[str] = []

    def check(self) -> None:
        for c in list(self.children):
            rc = c.proc.poll()
            if rc is None or rc == 0 or c.pid in self.seen or c.pid in self.killed:
                continue
            self.seen.add(c.pid)
            self.died.append(c.name)
            why = f"killed by {_signame(-rc)}" if rc < 0 else f"exit code {rc}"
            what = "results are missing" if c.name == "worldsim" else "the run goes on without it"
            error(f"{c.name} (pid {c.pid}) died: {why}; {what}")
            tail = log_tail(c.log_path)
            head = f"  last {len(tail)} lines of {c.log_path}:"
            console.print(head, soft_wrap=True, markup=False, highlight=False)
            for line in tail or ["(empty)"]:
                console.print(f"  | {line}", soft_wrap=True, markup=False, highlight=False)


def _run_in_memory(ns: argparse.Namespace, sc: Any) -> int:
    """worldsim, leader and agents as nodes of this process over the in-memory bus."""
    from zenform.nodes.inproc import Interrupted, run_inproc

    settings = settings_from_args(ns)
    prepare_out(ns.out, ns.force, scenario=ns.scenario)
    _provenance(ns.out, ns)

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM (a sweep's timeout) ends it as Ctrl-C does

    before = signal.signal(signal.SIGTERM, interrupt)
    try:
        world = run_inproc(
            sc,
            settings,
            ns.out,
            report=not ns.no_report,
            namespace=ns.namespace or "zenform/memory",
        )
    except Interrupted as stopped:  # the results of the run so far are written
        world = stopped.world
    finally:
        signal.signal(signal.SIGTERM, before)
    title = f"{sc.name}: in-memory, {settings.mode}"
    if world.stop_reason is not None:
        title += f" ({world.stop_reason} at t = {world.step * sc.dt:g} s)"
    console.print(metrics_table(world.metrics, title))
    say_results(ns.out)
    if world.stop_reason is not None:
        console.print("[yellow]interrupted[/yellow]: the results are those of the run so far")
        return 130
    return 0 if world.done else 1


def _provenance(out: Path, ns: argparse.Namespace) -> None:
    """out/provenance.json for this command (zenform/outputs/provenance.py); the
    run goes on without it where it cannot be written, and says so."""
    from zenform.outputs.provenance import write_provenance

    try:
        write_provenance(out, ["zenform", *getattr(ns, "argv", sys.argv[1:])])
    except OSError as exc:
        warn_all([f"{out / 'provenance.json'}: not written ({exc})"])


class FaultRunner:
    """Carries out the process faults of [[faults]] as the run's steps pass them.

    The network faults (partition, cut_pose_feed) are carried out by the nodes
    themselves; worldsim records every fault in events.jsonl, a process fault
    once reported here (report(index, edge, skipped)). A lockstep worldsim holds
    the fault's step until the report comes, so each is reported even when there
    was nothing to carry it out on: a process gone, or one another host runs.
    """

    def __init__(
        self,
        faults: tuple[Any, ...],
        dt: float,
        n_steps: int,
        children: list[Child],
        argvs: dict[str, list[str]],
        logs: Path,
        pids_file: Path,
        report: Callable[[int, str, bool], None] = lambda index, edge, skipped: None,
    ) -> None:
        # (step, index in the scenario's faults, fault, edge), in the order of steps
        self.todo = process_schedule(faults, dt, n_steps)
        self.report = report
        self.stopped: dict[int, Child] = {}  # fault index → the child it stopped
        self.killed: set[int] = set()  # pids this runner killed: no failure to report
        self.children, self.argvs, self.logs, self.pids_file = children, argvs, logs, pids_file

    def not_here(self) -> list[str]:
        """The process faults aimed at a process this launcher does not run."""
        return [
            f"{f.describe()}: {self._name(f)} is not run here; not carried out, not recorded"
            for _, _, f, edge in self.todo
            if edge == "begin" and self._name(f) not in self.argvs
        ]

    @staticmethod
    def _name(f: Any) -> str:
        return "leader" if "leader" in f.kind else f"agent-{f.robot}"

    def _child(self, name: str) -> Child | None:
        alive = [c for c in self.children if c.name == name and c.alive()]
        return alive[-1] if alive else None

    def _restart(self, name: str) -> None:
        old = self._child(name)
        if old is not None:
            self.killed.add(old.pid)
            old.signal(signal.SIGKILL)
            old.proc.wait(timeout=10)
        # the priority its first start asked for (a crashed one is no longer alive)
        nice = next((c.nice for c in reversed(self.children) if c.name == name), 0)
        self.children.append(Child(name, self.argvs[name], self.logs / f"{name}.log", nice=nice))
        with open(self.pids_file, "w") as f:
            json.dump({c.name: c.pid for c in self.children if c.alive()}, f)

    def _do(self, n: int, f: Any, edge: str) -> bool:
        """Carry out one fault edge; False if there was nothing to carry it out on."""
        name = self._name(f)
        if name not in self.argvs:  # another host's, or a robot left out by --robots
            return False
        child = self._child(name)
        if edge == "end":
            stopped = self.stopped.pop(n, None)
            if stopped is None or not stopped.alive():  # killed or restarted meanwhile
                return False
            stopped.signal(signal.SIGCONT)
            return True
        if f.kind in ("kill_agent", "kill_leader"):
            if child is None:
                return False
            self.killed.add(child.pid)
            child.signal(signal.SIGKILL)
        elif f.kind == "stop_agent":
            if child is None or child in self.stopped.values():  # gone, or stopped already
                return False
            child.signal(signal.SIGSTOP)
            self.stopped[n] = child
        else:  # restart_agent, restart_leader: started whether or not it was alive
            self._restart(name)
        return True

    def tick(self, step: int) -> None:
        """Carry out (and report) every fault edge due by `step`, worldsim's step."""
        while self.todo and self.todo[0][0] <= step:
            _, n, f, edge = self.todo.pop(0)
            done = self._do(n, f, edge)
            self.report(n, edge, not done)


def _watch(
    world: Child,
    stop: threading.Event,
    status: dict[str, Any],
    lock: threading.Lock,
    n_steps: int,
    quiet: bool,
    progress_bar: Any,
    on_time: Any = None,
    on_poll: Any = None,
) -> bool:
    """Wait for worldsim to finish, showing its live status; True if interrupted.

    on_time(step) is called with the run's step (the fault schedule),
    on_poll() on every poll (the children's deaths).
    """

    def sim_time() -> None:
        if on_time is not None:
            with lock:
                step = status.get("step")
            if step is not None:
                on_time(int(step))
        if on_poll is not None:
            on_poll()

    def info() -> str:
        with lock:
            s = dict(status)
        if not s:
            return "waiting for agents"
        return (
            f"t={s.get('t', 0):.1f}s  collisions={s.get('collisions', 0)}  "
            f"min dist={s.get('min_distance', -1):.2f}m  max err={s.get('max_error', -1):.2f}m  "
            f"alive={s.get('alive', 0)}"
        )

    if quiet:
        while world.alive() and not stop.is_set():
            sim_time()
            time.sleep(0.05)
        return stop.is_set()
    with progress_bar() as bar:
        task = bar.add_task("run", total=n_steps, info="")
        while world.alive() and not stop.is_set():
            with lock:
                step = int(status.get("step", 0))
            bar.update(task, completed=step, info=info())
            sim_time()
            time.sleep(0.05)
        bar.update(task, info=info())
    return stop.is_set()


def agents(ns: argparse.Namespace) -> int:
    """Start agents for some robots here, joining a run whose router is elsewhere."""
    sc = load_scenario(ns.scenario, ns.overrides)
    robots = parse_robots(ns.robots, sc.n_robots)
    check_agent_count(ns.robots, len(robots))
    if ns.secure is not None:  # the run's namespace is the secure dir's
        load_secure(ns, robots)
    if not ns.namespace:
        print("zenform agents: --namespace is required (the run's namespace)", file=sys.stderr)
        return 2
    check_namespace(ns.namespace)
    stop = stop_on_signals()
    realtime = ns.run_mode == "realtime"
    if ns.log_dir:
        ns.log_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="zenform-agents-") as tmp:
        resolved = write_scenario(sc, Path(tmp) / "scenario.toml")  # "One scenario file"
        congestion = "drop" if realtime else "block"
        common = _node_args(ns, resolved, ns.namespace, ns.connect, congestion, realtime)
        logs = ns.log_dir or Path(tmp)  # kept only with --log-dir; read here on a failure
        children = [
            Child(
                f"agent-{i}",
                python_module(
                    "agent", [*common, "--robot", str(i), "--ready-timeout", f"{ns.ready_timeout}"]
                ),
                logs / f"agent-{i}.log",
                nice=ns.nice if realtime else 0,
            )
            for i in robots
        ]
        warn_priority(children)
        # the agents' puts are made for this clock: it must be the run's
        # (docs/multi-host.md), and nothing here can ask the run before it starts
        mode = ns.run_mode + ("" if realtime else "; --run-mode realtime for a realtime run")
        console.print(
            f"agents {ns.robots} joining {ns.namespace} at {', '.join(ns.connect)} ({mode})"
            + (f" (logs in {ns.log_dir})" if ns.log_dir else "")
        )
        try:
            while any(c.alive() for c in children) and not stop.is_set():
                time.sleep(0.2)
        finally:
            stop_children(children)
        failed = [c for c in children if c.proc.returncode not in (0, None)]
        if stop.is_set():
            return 130
        for c in failed:  # what each said last: a router not there, a bad flag
            error(f"{c.name}: exit code {c.proc.returncode}: {_last_line(c.log_path)}")
    return 1 if failed else 0


def _last_line(log: Path | None) -> str:
    """The last non-empty line of a child's log ("no output" where there is none)."""
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines()] if log else []
    except OSError:
        lines = []
    return next((ln for ln in reversed(lines) if ln), "no output")


def router(ns: argparse.Namespace) -> int:
    """A standalone Zenoh router (for runs spread over several hosts)."""
    from zenform.transport.zenoh_bus import make_config, parse_cfg

    listen = ns.listen or [ROUTER_LISTEN]
    check_listen(listen, ns.secure, ns.allow_open)
    stop = stop_on_signals()
    extra: dict[str, Any] = {"scouting/delay": 0}
    if ns.secure is not None:
        from zenform.transport.security import secure_overrides

        extra.update(secure_overrides(ns.secure, "router", "router"))
    extra.update(parse_cfg(ns.cfg))
    bus = open_listening(
        make_config("router", listen=listen, config_file=ns.config, multicast=False, extra=extra),
        listen,
    )
    print(f"zenoh router listening on {', '.join(listen)}", flush=True)
    try:
        stop.wait()
    finally:
        bus.close()
    return 0
