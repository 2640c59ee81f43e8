"""Scenario files: TOML in, frozen dataclasses out, every bad value named.

A scenario is read with the stdlib `tomllib`, optionally patched with
`--set key=value` overrides, validated, and resolved: generators (a ring
formation, random start poses from the seed) are expanded so the resolved
scenario written next to every run's results replays it exactly.
"""

from __future__ import annotations

import copy
import math
import os
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from zenform.config.errors import ScenarioError, check_keys, fail, fmt
from zenform.config.faults import Fault, parse_faults
from zenform.config.network import NetworkConfig, parse_network
from zenform.config.runtime import RuntimeConfig, parse_runtime
from zenform.config.seeding import rng_for
from zenform.config.sensing import SensingConfig, parse_sensing
from zenform.law.control import ControlParams
from zenform.law.kinematics import FloatArray, wrap_angle
from zenform.law.leader import LeaderPlan, Segment


@dataclass(frozen=True)
class Scenario:
    """A fully resolved scenario.

    radius, range (N,) per robot (m); displacements (N, 2) in the global frame
    (m, eq 2); poses (N, 3) start poses [x, y, θ]; obstacles (M, 2) centres
    with obstacle_radius, obstacle_range (M,) (m).
    """

    name: str
    duration: float
    dt: float
    seed: int
    control: ControlParams
    leader: LeaderPlan
    radius: FloatArray
    range: FloatArray
    displacements: FloatArray
    poses: FloatArray
    obstacles: FloatArray
    obstacle_radius: FloatArray
    obstacle_range: FloatArray
    network: NetworkConfig = field(default_factory=NetworkConfig)
    faults: tuple[Fault, ...] = ()
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    agent: SensingConfig = field(default_factory=SensingConfig)
    # the [network], [[faults]], [runtime] and [agent] tables as written, kept only so
    # the resolved scenario.toml round-trips them; nodes read the typed fields
    sections: Mapping[str, Any] = field(default_factory=dict)
    # what is valid but surely unintended (an obstacle on a start pose); the
    # launcher and `zenform simulate` print these before a run
    warnings: tuple[str, ...] = field(default=(), compare=False)

    @property
    def n_robots(self) -> int:
        return int(self.poses.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.obstacles.shape[0])

    @property
    def n_steps(self) -> int:
        return round(self.duration / self.dt)

    def body_radius(self) -> FloatArray:
        """(N+M,) collision radii of robots then obstacles."""
        return np.concatenate([self.radius, self.obstacle_radius])

    def body_range(self) -> FloatArray:
        """(N+M,) APF ranges of robots then obstacles."""
        return np.concatenate([self.range, self.obstacle_range])


# What one machine is known to run; a scenario beyond these is an error naming the key.
MAX_ROBOTS = 1000  # what the reference simulator (zenform/law/simulate.py) was benchmarked for
MAX_OBSTACLES = 1024  # the obstacle list's wire limit, zenform/transport/wire.py MAX_OBSTACLES
MAX_STEPS = 10**7  # duration / dt: the recorded trajectory grows with it
MAX_LEADER_SPEED = 100.0  # m/s: beyond it a unicycle "formation" is a numerical accident

_SECTIONS = {
    "scenario": {"name", "duration", "dt", "seed"},
    "control": {"c1", "c2", "t_u", "v_t", "excitation", "v_max", "w_max"},
    "leader": {"pose", "segments"},
    "robots": {"radius", "range", "displacements", "poses", "ring", "random_poses"},
    "obstacles": {"position", "radius", "range"},
}
# Sections parsed by their own modules (zenform.config.network, .faults,
# .runtime, .sensing) into typed fields of Scenario.
_EXTRA_SECTIONS = {"network", "faults", "runtime", "agent"}


def _num(
    tbl: Mapping[str, Any],
    key: str,
    where: str,
    *,
    default: float | None = None,
    lo: float | None = None,
    lo_open: bool = False,
    allow_inf: bool = False,
) -> float:
    full = f"{where}.{key}"
    if key not in tbl:
        if default is None:
            raise ScenarioError(f"{full} is missing: expected a number")
        return default
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise fail(full, v, "a number")
    f = float(v)
    if math.isnan(f) or (math.isinf(f) and not allow_inf):
        raise fail(full, v, "a finite number")
    if lo is not None and (f <= lo if lo_open else f < lo):
        raise fail(full, v, f"a number {'>' if lo_open else '>='} {lo:g}")
    return f


def _vec(v: Any, key: str, length: int) -> list[float]:
    if not isinstance(v, list) or len(v) != length:
        raise fail(key, v, f"a list of {length} numbers")
    out = []
    for k, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise fail(f"{key}[{k}]", x, "a finite number")
        out.append(float(x))
    return out


def _table(raw: Mapping[str, Any], key: str, allowed: set[str]) -> Mapping[str, Any]:
    tbl = raw.get(key, {})
    if not isinstance(tbl, dict):
        raise fail(key, tbl, "a table")
    check_keys(tbl, key, allowed)
    return tbl


def _per_robot(v: Any, key: str, n: int, lo: float) -> FloatArray:
    vals = [v] * n if isinstance(v, int | float) and not isinstance(v, bool) else v
    arr = np.array(_vec(vals, key, n)) if isinstance(vals, list) else None
    if arr is None:
        raise fail(key, v, f"a number or a list of {n} numbers")
    if np.any(arr <= lo):
        raise fail(key, v, f"values > {lo}")
    return arr


def ring_displacements(radius: float, count: int, phase: float = 0.0) -> FloatArray:
    """(count, 2) displacements evenly on a circle of `radius` (m), first at `phase` (rad)."""
    a = phase + 2.0 * np.pi * np.arange(count) / count
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)


def random_poses(
    n: int, x: tuple[float, float], y: tuple[float, float], min_spacing: float, seed: int
) -> FloatArray:
    """(n, 3) poses uniform in the box x × y (m) at least `min_spacing` apart, θ uniform.

    Rejection sampling with a bounded number of draws; a box too small for n
    robots is an error rather than a hang.
    """
    rng = rng_for(seed, "random_poses")
    pts: list[FloatArray] = []
    for _ in range(2000 * max(n, 1)):
        if len(pts) == n:
            break
        p = np.array([rng.uniform(*x), rng.uniform(*y)])
        if all(np.hypot(*(p - q)) >= min_spacing for q in pts):
            pts.append(p)
    if len(pts) < n:
        raise ScenarioError(
            f"robots.random_poses: could place only {len(pts)} of {n} robots "
            f"{min_spacing} m apart in x={list(x)}, y={list(y)}; expected a larger box"
        )
    th = wrap_angle(rng.uniform(-np.pi, np.pi, size=n))
    return np.column_stack([np.array(pts).reshape(n, 2), th])


def _leader_speed(seg: Mapping[str, Any], where: str) -> float:
    v = _num(seg, "v", where)  # finite, as every number
    if abs(v) > MAX_LEADER_SPEED:
        raise fail(f"{where}.v", seg["v"], f"a speed |v| <= {MAX_LEADER_SPEED:g} m/s")
    return v


def _parse_leader(raw: Mapping[str, Any]) -> LeaderPlan:
    tbl = _table(raw, "leader", _SECTIONS["leader"])
    pose = _vec(tbl.get("pose", [0.0, 0.0, 0.0]), "leader.pose", 3)
    segs = tbl.get("segments")
    if not isinstance(segs, list) or not segs:
        raise fail("leader.segments", segs, "a non-empty list of {duration, v, w} tables")
    out = []
    for k, s in enumerate(segs):
        where = f"leader.segments[{k}]"
        if not isinstance(s, dict):
            raise fail(where, s, "a table {duration, v, w}")
        check_keys(s, where, {"duration", "v", "w"})
        out.append(
            Segment(
                duration=_num(s, "duration", where, lo=0.0, lo_open=True),
                v=_leader_speed(s, where),
                w=_num(s, "w", where, default=0.0),
            )
        )
    return LeaderPlan(pose=(pose[0], pose[1], pose[2]), segments=tuple(out))


def _parse_control(raw: Mapping[str, Any]) -> ControlParams:
    tbl = _table(raw, "control", _SECTIONS["control"])
    exc = tbl.get("excitation", {})
    if not isinstance(exc, dict):
        raise fail("control.excitation", exc, "a table {amplitude, period, duty}")
    check_keys(exc, "control.excitation", {"amplitude", "period", "duty"})
    duty = _num(exc, "duty", "control.excitation", default=0.8, lo=0.0)
    if duty > 1.0:
        raise fail("control.excitation.duty", exc["duty"], "a fraction in [0, 1]")
    inf = float("inf")
    return ControlParams(
        c1=_num(tbl, "c1", "control", default=0.1, lo=0.0, lo_open=True),
        c2=_num(tbl, "c2", "control", default=0.5, lo=0.0, lo_open=True),
        t_u=_num(tbl, "t_u", "control", default=1.0, lo=0.0, lo_open=True),
        v_t=_num(tbl, "v_t", "control", default=0.01, lo=0.0),
        amplitude=_num(exc, "amplitude", "control.excitation", default=0.5, lo=0.0),
        period=_num(exc, "period", "control.excitation", default=4.0, lo=0.0, lo_open=True),
        duty=duty,
        v_max=_num(tbl, "v_max", "control", default=inf, lo=0.0, lo_open=True, allow_inf=True),
        w_max=_num(tbl, "w_max", "control", default=inf, lo=0.0, lo_open=True, allow_inf=True),
    )


def _parse_robots(raw: Mapping[str, Any], seed: int) -> tuple[FloatArray, ...]:
    tbl = _table(raw, "robots", _SECTIONS["robots"])
    if ("displacements" in tbl) == ("ring" in tbl):
        raise ScenarioError("robots: expected exactly one of displacements = [...] or ring = {...}")
    if "ring" in tbl:
        ring = tbl["ring"]
        if not isinstance(ring, dict):
            raise fail("robots.ring", ring, "a table {radius, count, phase}")
        check_keys(ring, "robots.ring", {"radius", "count", "phase"})
        count = ring.get("count")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise fail("robots.ring.count", count, "an integer >= 1")
        if count > MAX_ROBOTS:
            raise fail("robots.ring.count", count, f"at most {MAX_ROBOTS} robots")
        disp = ring_displacements(
            _num(ring, "radius", "robots.ring", lo=0.0, lo_open=True),
            count,
            _num(ring, "phase", "robots.ring", default=0.0),
        )
    else:
        d = tbl["displacements"]
        if not isinstance(d, list) or not d:
            raise fail("robots.displacements", d, "a non-empty list of [dx, dy]")
        if len(d) > MAX_ROBOTS:
            many = f"<{len(d)} entries>"
            raise fail("robots.displacements", many, f"at most {MAX_ROBOTS} robots")
        disp = np.array([_vec(p, f"robots.displacements[{k}]", 2) for k, p in enumerate(d)])
    n = disp.shape[0]
    radius = _per_robot(tbl.get("radius", 0.3), "robots.radius", n, 0.0)
    rng_ = _per_robot(tbl.get("range", 1.2), "robots.range", n, 0.0)
    if np.any(rng_ <= radius):
        raise fail("robots.range", tbl.get("range"), "ranges R greater than radii r")
    if ("poses" in tbl) == ("random_poses" in tbl):
        raise ScenarioError("robots: expected exactly one of poses = [...] or random_poses = {...}")
    if "poses" in tbl:
        p = tbl["poses"]
        if not isinstance(p, list) or len(p) != n:
            raise fail("robots.poses", p, f"a list of {n} [x, y, theta] (one per displacement)")
        poses = np.array([_vec(q, f"robots.poses[{k}]", 3) for k, q in enumerate(p)])
        poses[:, 2] = wrap_angle(poses[:, 2])
    else:
        rp = tbl["random_poses"]
        if not isinstance(rp, dict) or set(rp) - {"x", "y", "min_spacing"}:
            raise fail(
                "robots.random_poses", rp, "a table {x = [lo, hi], y = [lo, hi], min_spacing}"
            )
        bx = _vec(rp.get("x"), "robots.random_poses.x", 2)
        by = _vec(rp.get("y"), "robots.random_poses.y", 2)
        for key, (lo, hi) in (("x", bx), ("y", by)):
            if hi <= lo:
                raise fail(f"robots.random_poses.{key}", [lo, hi], "[lo, hi] with hi > lo")
        spacing = _num(
            rp, "min_spacing", "robots.random_poses", default=float(np.max(rng_)), lo=0.0
        )
        poses = random_poses(n, (bx[0], bx[1]), (by[0], by[1]), spacing, seed)
    return radius, rng_, disp, poses


def _parse_obstacles(raw: Mapping[str, Any]) -> tuple[FloatArray, FloatArray, FloatArray]:
    obs = raw.get("obstacles", [])
    if not isinstance(obs, list):
        raise fail("obstacles", obs, "an array of tables [[obstacles]]")
    if len(obs) > MAX_OBSTACLES:
        raise fail("obstacles", f"<{len(obs)} entries>", f"at most {MAX_OBSTACLES} obstacles")
    pos, rad, rng_ = [], [], []
    for k, o in enumerate(obs):
        where = f"obstacles[{k}]"
        if not isinstance(o, dict):
            raise fail(where, o, "a table {position, radius, range}")
        check_keys(o, where, _SECTIONS["obstacles"])
        pos.append(_vec(o.get("position"), f"{where}.position", 2))
        r = _num(o, "radius", where, default=0.3, lo=0.0, lo_open=True)
        R = _num(o, "range", where, default=1.2, lo=0.0, lo_open=True)
        if r >= R:
            raise fail(f"{where}.range", R, f"a range greater than radius {r}")
        rad.append(r)
        rng_.append(R)
    return np.array(pos).reshape(-1, 2), np.array(rad), np.array(rng_)


def start_overlaps(
    poses: FloatArray, radius: FloatArray, obstacles: FloatArray, obstacle_radius: FloatArray
) -> list[str]:
    """Warnings for start poses whose bodies overlap an obstacle's or another
    robot's: centre distance < the two radii's sum, a body contact at t = 0
    (metrics.json `body_contacts`), and a collision too where it is < r, the
    collision radius `collisions` counts (zenform/outputs/metrics.py). At most
    5 listed, then how many more."""
    out: list[str] = []
    hits = 0

    def said(where: str, d: float, reach: float, what: str, r: float) -> None:
        """`where` holds {d}, the distance."""
        nonlocal hits
        hits += 1
        if len(out) < 5:
            also = f"; closer than r = {r:.3g} m, a collision too" if d < r else ""
            out.append(
                f"{where.format(d=f'{d:.3g}')}, less than {what} = {reach:.3g} m: their "
                f"bodies overlap at t = 0 (a body contact{also})"
            )

    def pose(i: int) -> str:
        return f"robots.poses[{i}] = {poses[i].round(3).tolist()}"

    if poses.shape[0] and obstacles.shape[0]:
        d = np.hypot(*(poses[:, None, :2] - obstacles[None]).transpose(2, 0, 1))
        reach = radius[:, None] + obstacle_radius[None]
        for i, j in np.argwhere(d < reach):
            where = f"{pose(i)} is {{d}} m from obstacles[{j}].position = "
            where += str(obstacles[j].round(3).tolist())
            said(where, d[i, j], reach[i, j], "robot radius + obstacle radius", obstacle_radius[j])
    n = poses.shape[0]
    if n > 1:
        iu, ju = np.triu_indices(n, 1)
        d = np.hypot(*(poses[iu, :2] - poses[ju, :2]).T)
        for k in np.flatnonzero(d < radius[iu] + radius[ju]):
            i, j = int(iu[k]), int(ju[k])
            said(
                f"{pose(i)} and {pose(j)} are {{d}} m apart",
                d[k],
                radius[i] + radius[j],
                "the sum of their radii",
                max(radius[i], radius[j]),
            )
    if hits > 5:
        out.append(f"... and {hits - 5} more overlaps at t = 0")
    return out


def parse_scenario(raw: Mapping[str, Any]) -> Scenario:
    """Validate a scenario mapping (as read from TOML) and resolve its generators."""
    if not isinstance(raw, Mapping):
        raise fail("scenario file", raw, "a TOML document")
    for k in raw:
        if k not in _SECTIONS and k not in _EXTRA_SECTIONS:
            known = sorted(set(_SECTIONS) | _EXTRA_SECTIONS)
            raise ScenarioError(f"[{k}]: unknown section; expected one of {known}")
    meta = _table(raw, "scenario", _SECTIONS["scenario"])
    name = meta.get("name", "unnamed")
    if not isinstance(name, str) or not name:
        raise fail("scenario.name", name, "a non-empty string")
    seed = meta.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise fail("scenario.seed", seed, "an integer >= 0")
    duration = _num(meta, "duration", "scenario", lo=0.0, lo_open=True)
    dt = _num(meta, "dt", "scenario", default=0.01, lo=0.0, lo_open=True)
    if dt > duration:
        raise fail("scenario.dt", dt, f"a step no longer than the duration {duration}")
    if duration / dt > MAX_STEPS:
        raise fail(
            "scenario.dt",
            dt,
            f"at most {MAX_STEPS:.0e} steps of the duration {duration:g} s "
            f"(dt >= {duration / MAX_STEPS:g}); got {duration / dt:.3g} steps",
        )
    control = _parse_control(raw)
    leader = _parse_leader(raw)
    radius, rng_, disp, poses = _parse_robots(raw, seed)
    obs, orad, orng = _parse_obstacles(raw)
    n = disp.shape[0]
    network = parse_network(raw.get("network"), n_robots=n)
    faults = parse_faults(raw.get("faults"), n)
    runtime = parse_runtime(raw.get("runtime"), n)
    agent = parse_sensing(raw.get("agent"))
    arrays = (radius, rng_, disp, poses, obs, orad, orng)

    for a in arrays:
        a.setflags(write=False)
    return Scenario(
        name=name,
        duration=duration,
        dt=dt,
        seed=seed,
        control=control,
        leader=leader,
        radius=radius,
        range=rng_,
        displacements=disp,
        poses=poses,
        obstacles=obs,
        obstacle_radius=orad,
        obstacle_range=orng,
        network=network,
        faults=faults,
        runtime=runtime,
        agent=agent,
        sections={k: copy.deepcopy(raw[k]) for k in _EXTRA_SECTIONS if k in raw},
        warnings=(
            *start_overlaps(poses, radius, obs, orad),
            *late_faults(faults, dt, round(duration / dt)),
        ),
    )


def late_faults(faults: Sequence[Fault], dt: float, n_steps: int) -> list[str]:
    """Warnings for scripted faults at or after the run's last step: they never
    happen (and no event says so, since events record only what happened). A
    fault begins at the step ceil(at/dt) (zenform/nodes/world/events.py)."""
    return [
        f"[[faults]] {f.describe()}: at or after the run's last step "
        f"(t = {(n_steps - 1) * dt:g} s); it will not happen"
        for f in faults
        if max(0, math.ceil(f.at / dt - 1e-9)) >= n_steps
    ]


_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")


def parse_value(text: str) -> Any:
    """A --set (or --vary) value: TOML (`0.05`, `true`, `[1, 2]`, `"a b"`), or a bare
    word (`realtime`) taken as a string, as a shell user expects; ScenarioError else."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if _BARE_WORD.match(text):
            return text
        raise ScenarioError(
            f'{fmt(text)}: expected a TOML value (0.05, true, [1, 2], "text") or a bare word'
        ) from None


def apply_overrides(raw: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Return a copy of `raw` with `section.key=value` overrides (TOML values) applied."""
    out = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise ScenarioError(f"--set {fmt(item)}: expected key=value, e.g. control.c2=0.4")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) < 2 or not all(parts):
            raise ScenarioError(f"--set {fmt(item)}: expected a dotted key like control.c2")
        node: Any = out
        where = ""  # the key so far, for the errors
        for p in parts[:-1]:
            node = _child(node, p, where, item, create=True)
            where = f"{where}.{p}" if where else p
            if not isinstance(node, dict | list):
                raise ScenarioError(f"--set {fmt(item)}: {where} is not a table")
        last = parts[-1]
        try:
            value = parse_value(text.strip())
        except ScenarioError as exc:
            raise ScenarioError(f"--set {fmt(item)}: {exc}") from None
        if isinstance(node, list):  # an element of an array: obstacles.1.radius, poses.0
            _child(node, last, where, item, create=False)
            node[int(last)] = value
        else:
            node[last] = value
    return out


def _child(node: dict[str, Any] | list[Any], part: str, where: str, item: str, create: bool) -> Any:
    """`node[part]` for an override's key: a table's key (made if `create`), or
    an array's element by its index (obstacles.1 is the file's second [[obstacles]])."""
    if isinstance(node, dict):
        return node.setdefault(part, {}) if create else node[part]
    n = len(node)
    if not (part.isascii() and part.isdigit() and int(part) < n):  # no "²", no "-1"
        expected = f"an index 0..{n - 1}, e.g. {where}.0" if n else "none: the array is empty"
        raise ScenarioError(
            f"--set {fmt(item)}: {where} is an array of {n}; {fmt(part)} is not an index "
            f"of it (expected {expected})"
        )
    return node[int(part)]


def load_scenario(path: str | Path, overrides: Iterable[str] = ()) -> Scenario:
    """Read, patch and validate a scenario file; errors name the file and key."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such scenario file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    try:
        return parse_scenario(apply_overrides(raw, overrides))
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """The resolved scenario as a TOML-ready mapping (generators expanded)."""
    ctl = sc.control
    control: dict[str, Any] = {
        "c1": ctl.c1,
        "c2": ctl.c2,
        "t_u": ctl.t_u,
        "v_t": ctl.v_t,
        "excitation": {"amplitude": ctl.amplitude, "period": ctl.period, "duty": ctl.duty},
    }
    if math.isfinite(ctl.v_max):
        control["v_max"] = ctl.v_max
    if math.isfinite(ctl.w_max):
        control["w_max"] = ctl.w_max
    out: dict[str, Any] = {
        "scenario": {"name": sc.name, "duration": sc.duration, "dt": sc.dt, "seed": sc.seed},
        "control": control,
        "leader": {
            "pose": list(sc.leader.pose),
            "segments": [{"duration": s.duration, "v": s.v, "w": s.w} for s in sc.leader.segments],
        },
        "robots": {
            "radius": sc.radius.tolist(),
            "range": sc.range.tolist(),
            "displacements": sc.displacements.tolist(),
            "poses": sc.poses.tolist(),
        },
        "obstacles": [
            {"position": p.tolist(), "radius": float(r), "range": float(R)}
            for p, r, R in zip(sc.obstacles, sc.obstacle_radius, sc.obstacle_range, strict=True)
        ],
    }
    out.update(copy.deepcopy(dict(sc.sections)))
    return out


def dump_scenario(sc: Scenario) -> str:
    """The resolved scenario as TOML text; `parse_scenario` of it gives `sc` back."""
    return tomli_w.dumps(scenario_to_dict(sc))


def write_scenario(sc: Scenario, path: str | Path) -> Path:
    """`dump_scenario(sc)` written to `path` atomically: the launcher's children
    read the file it wrote while worldsim writes the same text again, and a
    reader must see one whole file or the other (launch/main.py)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # one per writer
    try:
        tmp.write_text(dump_scenario(sc), encoding="utf-8")
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
