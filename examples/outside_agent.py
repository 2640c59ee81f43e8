"""An agent written from docs/wire.md alone: plain zenoh-python and msgpack, no zenform.

It drives robot I of a run: on each odometry message (step k) it shares its
pose on <ns>/robot/<I>/pose, then answers with one command of step k, a
proportional controller toward the leader's position plus (--dx, --dy).

    python examples/outside_agent.py --connect tcp/127.0.0.1:7447 \
        --namespace zenform/demo --robot 2 --dx -2 --dy -3.5 [--realtime]

against a run that listens there, in that namespace, and leaves robot 2 to it:

    zenform run scenarios/paper.toml --listen tcp/127.0.0.1:7447 \
        --namespace zenform/demo --robots 0-1,3-14 [--run-mode realtime]

--realtime for a realtime run: its puts then drop rather than wait when the
network is congested, as docs/wire.md says realtime streams do.
"""

import argparse
import json
import math
import signal
import threading
import time

import msgpack
import zenoh

POSE, COMMAND, LEADER, TELEMETRY, CONTROL = 1, 2, 3, 5, 7

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--connect", required=True, help="the run's router, e.g. tcp/127.0.0.1:7447")
p.add_argument("--namespace", required=True, help="the run's namespace, e.g. zenform/demo")
p.add_argument("--robot", type=int, required=True)
p.add_argument("--dx", type=float, default=0.0, help="displacement from the leader (m)")
p.add_argument("--dy", type=float, default=0.0)
p.add_argument("--realtime", action="store_true", help="the run is realtime (puts may drop)")
a = p.parse_args()
ns, i = a.namespace, a.robot

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
conf.insert_json5("scouting/multicast/enabled", "false")
for _ in range(50):  # the router may still be starting: retry for ~10 s
    try:
        session = zenoh.open(conf)
        break
    except zenoh.ZError:
        time.sleep(0.2)
else:
    raise SystemExit(f"no router at {a.connect}")

leader = [0.0, 0.0, 0.0, 0.0]  # x, y, theta, v: the latest leader state
done = threading.Event()
dropped = 0
# lockstep loses nothing; realtime never waits (the latest pose wins)
cc = zenoh.CongestionControl.DROP if a.realtime else zenoh.CongestionControl.BLOCK
opts = {"congestion_control": cc}
pose_pub = session.declare_publisher(f"{ns}/robot/{i}/pose", **opts)
cmd_pub = session.declare_publisher(f"{ns}/robot/{i}/cmd", **opts)


def unpack(sample, kind):
    global dropped
    try:
        m = msgpack.unpackb(sample.payload.to_bytes())
    except ValueError:  # not msgpack: dropped and counted, as zenform does
        m = None
    if not (isinstance(m, list) and len(m) >= 6 and m[0] == 1 and m[1] == kind):
        dropped += 1
        return None
    return m


def on_leader(sample):
    m = unpack(sample, LEADER)  # [1, 3, -1, step, t, t_wall, x, y, theta, v, w, seq]
    if m is not None:
        leader[:] = m[6:10]


def on_odom(sample):
    m = unpack(sample, POSE)  # [1, 1, i, step, t, t_wall, x, y, theta, v, w, seq]
    if m is None:
        return
    step, t, t_sense, (x, y, th) = m[3], m[4], m[5], m[6:9]
    pose_pub.put(msgpack.packb([1, POSE, i, step, t, time.time(), x, y, th]))
    gx, gy = leader[0] + a.dx, leader[1] + a.dy
    dist = math.hypot(gx - x, gy - y)
    bearing = math.atan2(gy - y, gx - x) - th
    alpha = math.atan2(math.sin(bearing), math.cos(bearing))  # heading error in (-pi, pi]
    v = max(-1.0, min(1.0, 0.8 * dist * math.cos(alpha)))
    w = max(-2.0, min(2.0, 2.0 * alpha)) if dist > 0.05 else 0.0
    body = [float(v), float(w), float(t_sense), float(gx), float(gy), float(leader[2]), False]
    cmd_pub.put(msgpack.packb([1, COMMAND, i, step, float(t), time.time(), *body]))


def on_control(sample):
    m = unpack(sample, CONTROL)  # [1, 7, -1, 0, 0.0, t_wall, command, params]
    if m is not None and m[6] == "stop":
        summary = {"summary": True, "dropped": dropped}  # latency.json: this agent's figures
        msg = [1, TELEMETRY, i, 0, 0.0, time.time(), summary]
        session.put(f"{ns}/robot/{i}/telemetry", msgpack.packb(msg))
        done.set()


subs = [
    session.declare_subscriber(f"{ns}/leader/state", on_leader),
    session.declare_subscriber(f"{ns}/robot/{i}/odom", on_odom),
    session.declare_subscriber(f"{ns}/world/control", on_control),
]
token = session.liveliness().declare_token(f"{ns}/robot/{i}/alive")  # worldsim waits for it
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda *_: done.set())
done.wait()
time.sleep(0.2)  # let the summary leave before the session closes
session.close()
