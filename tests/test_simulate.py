import numpy as np
import pytest

import zenform.law.simulate as sim
from tests.conftest import SCENARIOS, general_step_only, small_raw
from zenform.config.scenario import load_scenario, parse_scenario
from zenform.law.simulate import Trajectory, simulate
from zenform.outputs.metrics import compute_metrics, position_error


def test_free_formation_converges():
    sc = parse_scenario(small_raw(n=4, duration=120.0, dt=0.02))
    tr = simulate(sc)
    err = position_error(tr, sc)
    assert err[0].max() > 2.0  # it really started away from the formation
    m = compute_metrics(tr, sc)
    assert m["collisions"] == 0
    assert m["settle_time_s"] < 100.0 and m["final_max_position_error"] < 0.01
    # headings converge to the leader's too
    dth = np.angle(np.exp(1j * (tr.pose[-1, :, 2] - tr.leader[-1, 2])))
    assert np.abs(dth).max() < 0.05


def test_duration_is_the_run_s_in_whole_steps_at_any_sample_rate():
    """It was t[-1] + dt: 2.91 s for a 3 s run sampled every 10th step, and a
    float residue (3.0000000000000004) at every step."""
    sc = parse_scenario(small_raw(n=2, duration=3.0, dt=0.01))
    for k in (1, 10, 7):
        assert compute_metrics(simulate(sc, log_every=k), sc)["duration_s"] == 3.0, k
    cut = simulate(sc)  # an interrupted run: through the step after its last sample
    part = Trajectory(**{f: getattr(cut, f)[:150] for f in Trajectory.__dataclass_fields__})
    assert compute_metrics(part, sc)["duration_s"] == 1.5
    assert compute_metrics(part, sc)["complete"] is False
    assert compute_metrics(cut, sc)["complete"] is True
    # one sample, every 10th step of a 5-step run: complete, told the step
    short = parse_scenario(small_raw(n=2, duration=0.05, dt=0.01))
    one = simulate(short, log_every=10)
    assert one.t.size == 1 and compute_metrics(one, short, 10)["duration_s"] == 0.05
    assert compute_metrics(one, short, 10)["complete"] is True


def test_a_run_that_ends_before_it_settles_has_no_settle_time_and_nothing_after():
    """Its last sample would otherwise pass for a settle time, and a rate over
    the one step after it for a pose rate (400 Hz from robots sending 100)."""
    from zenform.outputs.metrics import pose_rates

    sc = parse_scenario(small_raw(n=4, duration=3.0, dt=0.02))
    m = compute_metrics(simulate(sc), sc)
    assert m["settled"] is False and m["final_max_position_error"] > 0.1
    assert m["settle_time_s"] is None and m["rms_error_after_settle"] is None
    t = np.arange(0.0, 3.0, 0.05)
    series = [(t, np.round(100 * (t + 0.05)))] * 4  # 100 poses/s, counted at 20 Hz
    r = pose_rates(series, m["settle_time_s"], m["duration_s"])
    assert r["pose_rate_hz_after_settle"] is None
    assert r["pose_rate_hz_before_settle"] == pytest.approx(100.0, rel=0.01)
    # settled 0.02 s before the end: too short a span for a rate
    assert pose_rates(series, 2.98, 3.0)["pose_rate_hz_after_settle"] is None
    assert pose_rates(series, 1.0, 3.0)["pose_rate_hz_after_settle"] == pytest.approx(100.0, 0.05)


def test_seeded_runs_are_bit_for_bit_repeatable():
    sc = parse_scenario(small_raw(n=5, duration=20.0, obstacles=[[-2.0, 0.0]]))
    a, b = simulate(sc), simulate(sc)
    for f in Trajectory.FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f


def test_dense_and_verlet_pairs_agree():
    raw = small_raw(n=12, duration=30.0, obstacles=[[-2.0, 0.0], [-2.0, 2.5], [-2.0, -2.5]])
    raw["robots"]["ring"]["radius"] = 6.0
    sc = parse_scenario(raw)
    dense = simulate(sc, pair_finder="dense")
    verlet = simulate(sc, pair_finder="verlet")
    assert dense.frozen.any()  # the APF was really exercised
    for f in Trajectory.FIELDS:
        assert np.array_equal(getattr(dense, f), getattr(verlet, f)), f


def test_log_every_subsamples_the_same_run(tmp_path):
    sc = parse_scenario(small_raw(n=3, duration=5.0))
    full, sub = simulate(sc), simulate(sc, log_every=7)
    assert np.array_equal(full.pose[::7], sub.pose) and np.array_equal(full.t[::7], sub.t)
    sub.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    assert np.array_equal(back.v, sub.v) and back.frozen.dtype == bool


def test_paper_section_5_headline_results():
    """The paper: no collisions, freezing only early (≈25 s), convergence in ≈100 s."""
    sc = load_scenario(SCENARIOS / "paper.toml")
    tr = simulate(sc)
    m = compute_metrics(tr, sc)
    assert m["collisions"] == 0
    assert m["min_obstacle_distance"] > 0.3 and m["min_robot_distance"] > 0.3
    assert 0 < m["last_freeze_time_s"] < 30.0
    assert m["settle_time_s"] < 150.0  # well before the 250 s end
    assert m["final_max_position_error"] < 0.1
    # the velocity peaks happen near obstacles, inside an APF range
    assert m["max_abs_v"] > 1.0 and m["max_abs_v_obstacle_distance"] < 1.2


def test_paper_scenario_with_bases_limited_to_2_m_s_still_avoids_and_converges():
    """The limit the realtime runtime test uses (tests/test_runtime.py): it
    takes the 13 m/s peaks away, not the avoidance or the convergence."""
    sc = load_scenario(SCENARIOS / "paper.toml", ["control.v_max=2.0", "scenario.duration=90"])
    m = compute_metrics(simulate(sc), sc)
    assert m["max_abs_v"] == pytest.approx(2.0)
    assert m["collisions"] == 0 and m["min_robot_distance"] > 0.4
    assert m["settled"] and m["final_max_position_error"] < 0.05


def _plain_simulate(sc, steps):
    """The reference loop as first written (fancy indexing, masks, column by
    column), independent of the tuned control.py/kinematics.py code paths."""
    from zenform.law.control import _dVdl_active, excitation
    from zenform.law.kinematics import STRAIGHT_EPS, wrap_angle
    from zenform.law.pairs import DensePairs

    n, p = sc.n_robots, sc.control
    pairs = DensePairs(n, sc.body_radius(), sc.body_range()).pairs(None)
    t_all = np.arange(steps) * sc.dt
    lead, lead_v, lead_w = sc.leader.states(t_all)
    pose = np.array(sc.poses, dtype=np.float64)
    bodies = np.empty((n + sc.n_obstacles, 2))
    bodies[n:] = sc.obstacles
    frozen, held, t_ref = np.zeros(n, dtype=bool), np.zeros((n, 3)), np.full(n, -np.inf)
    out = {f: [] for f in ("pose", "desired", "v", "w", "frozen")}
    for k in range(steps):
        t = float(t_all[k])
        bodies[:n] = pose[:, :2]
        d = pose[:, :2][pairs.pi] - bodies[pairs.pj]
        dist = np.hypot(d[:, 0], d[:, 1])
        near = dist < pairs.R
        inside = np.bincount(pairs.pi[near], minlength=n) > 0
        act = np.flatnonzero(near & (dist > pairs.r))
        grad = np.zeros((n, 2))
        if act.size:
            coef = _dVdl_active(dist[act], pairs.r[act], pairs.R[act]) / dist[act]
            grad[:, 0] = np.bincount(pairs.pi[act], coef * d[act, 0], minlength=n)
            grad[:, 1] = np.bincount(pairs.pi[act], coef * d[act, 1], minlength=n)
        live = np.empty((n, 3))
        live[:, :2] = lead[k, :2] + sc.displacements
        live[:, 2] = lead[k, 2]
        take = inside & (~frozen | (t - t_ref >= p.t_u - 1e-9))
        held = np.where(take[:, None], live, held)
        t_ref = np.where(take, t, t_ref)
        ref = np.where(inside[:, None], held, live)
        frozen = inside.copy()
        v_r = np.where(frozen, 0.0, float(lead_v[k]))
        w_r = np.where(frozen, 0.0, float(lead_w[k]))
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        P_x = ref[:, 0] - pose[:, 0] - grad[:, 0]
        P_y = ref[:, 1] - pose[:, 1] - grad[:, 1]
        E_x, E_y = c * P_x + s * P_y, -s * P_x + c * P_y
        v = v_r + p.c2 * E_x
        w = w_r + excitation(t, p) * np.tanh(E_y) + p.c1 * wrap_angle(ref[:, 2] - pose[:, 2])
        v = np.where(np.abs(v) < p.v_t, np.where(v < 0.0, -p.v_t, p.v_t), v)
        v, w = np.clip(v, -p.v_max, p.v_max), np.clip(w, -p.w_max, p.w_max)
        for f, x in (("pose", pose), ("desired", ref), ("v", v), ("w", w), ("frozen", frozen)):
            out[f].append(x.copy())
        dth = w * sc.dt
        th, th1 = pose[:, 2], pose[:, 2] + dth
        arc = np.abs(dth) > STRAIGHT_EPS
        ratio = np.where(arc, v * sc.dt / np.where(arc, dth, 1.0), 0.0)
        mid = th + 0.5 * dth
        dx = np.where(arc, ratio * (np.sin(th1) - np.sin(th)), v * sc.dt * np.cos(mid))
        dy = np.where(arc, ratio * (np.cos(th) - np.cos(th1)), v * sc.dt * np.sin(mid))
        pose = np.column_stack([pose[:, 0] + dx, pose[:, 1] + dy, wrap_angle(th1)])
    return {f: np.array(x) for f, x in out.items()}


@pytest.mark.parametrize(
    "overrides, finder",
    [([], "dense"), ([], "verlet"), (["control.v_max=2.0", "control.w_max=1.5"], "dense")],
)
def test_tuned_loop_equals_the_plain_one_on_the_barrier_crossing(overrides, finder):
    """The paper's first 25 s (the barrier crossing, every freeze): the tuned
    simulate() equals a straightforward re-implementation to 1e-12."""
    sc = load_scenario(SCENARIOS / "paper.toml", overrides)
    steps = 2500
    tr = simulate(sc, steps=steps, pair_finder=finder)
    plain = _plain_simulate(sc, steps)
    assert plain["frozen"].any() and (np.abs(plain["v"]) > 1.0).any()  # APF really exercised
    for f, x in plain.items():
        if x.dtype == bool:
            assert np.array_equal(getattr(tr, f), x), f
        else:
            np.testing.assert_allclose(getattr(tr, f), x, rtol=0, atol=1e-12, err_msg=f)


@pytest.mark.parametrize(
    "overrides, finder",
    [([], "dense"), ([], "verlet"), (["control.v_max=2.0", "control.w_max=1.5"], "dense")],
)
def test_the_loops_fast_path_changes_no_bit(monkeypatch, overrides, finder):
    """control.FreeStep and kinematics.ArcStep (the step with nobody near or
    frozen, in buffers) against formation_step and integrate_unicycle alone,
    over the paper's barrier crossing: the same bits, not only close."""
    sc = load_scenario(SCENARIOS / "paper.toml", overrides)
    fast = simulate(sc, steps=2500, pair_finder=finder)
    general_step_only(monkeypatch, sim)
    general = simulate(sc, steps=2500, pair_finder=finder)
    assert general.frozen.any() and not general.frozen.all()  # both paths were taken
    for f in Trajectory.FIELDS:
        assert getattr(fast, f).tobytes() == getattr(general, f).tobytes(), f


def _counted_run(monkeypatch, sc, skip: bool, steps: int):
    """simulate() with its FreeStep counted: (trajectory, calls, declined, tests);
    skip=False withholds dt from it, so it tests every pair at every call."""
    base, calls, made = sim.FreeStep, {"n": 0, "declined": 0}, []

    class Counted(base):
        def __init__(self, pose, p, cos_th, sin_th, dt=None):
            super().__init__(pose, p, cos_th, sin_th, dt if skip else None)
            made.append(self)

        def __call__(self, *args):
            calls["n"] += 1
            taken = super().__call__(*args)
            calls["declined"] += not taken
            return taken

    monkeypatch.setattr(sim, "FreeStep", Counted)
    tr = simulate(sc, steps=steps)
    monkeypatch.setattr(sim, "FreeStep", base)
    (free,) = made
    return tr, calls["n"], calls["declined"], free.tests


@pytest.mark.parametrize("overrides", [[], ["control.v_max=2.0"]])
def test_the_pair_test_is_skipped_only_where_it_would_pass(monkeypatch, overrides):
    """The reference loop's FreeStep, told dt, skips its pair test while no pair
    can have come within range since the last test. Over the paper's first 60 s
    (the crossing, then the approach to the ring, robots coming into range
    after free steps) that changes no bit against a test at every step, and
    most tests are skipped."""
    sc = load_scenario(SCENARIOS / "paper.toml", overrides)
    skipping, calls, declined, tests = _counted_run(monkeypatch, sc, True, 6000)
    assert declined > 0 and tests < 0.5 * calls
    every, calls, declined, tests = _counted_run(monkeypatch, sc, False, 6000)
    assert declined > 0 and tests == calls
    for f in Trajectory.FIELDS:
        assert getattr(skipping, f).tobytes() == getattr(every, f).tobytes(), f


def test_a_run_into_given_arrays_is_the_same_run():
    """simulate(out=...) writes the samples into arrays laid out in one buffer
    (what report workers share, zenform/outputs/drawing.py): the same bits as
    the arrays it makes itself; arrays of another shape are refused, named."""
    sc = load_scenario(SCENARIOS / "paper.toml")
    k = sim.samples(sc, 3, 600)
    buffer = bytearray(Trajectory.nbytes(k, sc.n_robots))
    into = Trajectory.in_buffer(k, sc.n_robots, buffer)
    tr = simulate(sc, steps=600, log_every=3, out=into)
    assert tr is into and tr.pose.base is not None  # a view of the buffer
    alone = simulate(sc, steps=600, log_every=3)
    for f in Trajectory.FIELDS:
        assert getattr(tr, f).tobytes() == getattr(alone, f).tobytes(), f
    short = Trajectory.in_buffer(k - 1, sc.n_robots, buffer)
    with pytest.raises(ValueError, match=r"out\.t: float64 \(199,\); expected float64 \(200,\)"):
        simulate(sc, steps=600, log_every=3, out=short)


def _free_case(rng, n=6, m=3):
    """Robots and obstacles with radii and ranges, and a pose buffer."""
    from zenform.law.pairs import DensePairs

    r = rng.uniform(0.1, 0.3, n + m)
    R = r + rng.uniform(0.3, 1.0, n + m)
    pose = np.column_stack([rng.uniform(-20, 20, (n, 2)), rng.uniform(-4, 4, n)])
    bodies = np.empty((n + m, 2))
    bodies[:n] = pose[:, :2]
    bodies[n:] = rng.uniform(-20, 20, (m, 2))
    return pose, bodies, DensePairs(n, r, R).pairs(None), r, R


def test_arc_step_is_integrate_unicycle_with_robots_that_do_not_turn():
    """kinematics.ArcStep in place against integrate_unicycle, bit for bit, where
    every robot turns, where some go straight (ω = 0, or |ω dt| at and just
    within STRAIGHT_EPS) and where none turns."""
    from zenform.law.kinematics import STRAIGHT_EPS, ArcStep, integrate_unicycle

    rng = np.random.default_rng(11)
    dt = 0.01
    for case in range(300):
        n = int(rng.integers(1, 16))
        pose = np.column_stack([rng.uniform(-30, 30, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
        v, w = rng.normal(0, 3, n), rng.normal(0, 2, n)
        still = rng.random(n) < [0.0, 0.2, 1.0][case % 3]
        edge = STRAIGHT_EPS / dt * rng.choice([0.0, 1.0, 0.5, -1.0, 1.0 + 1e-6], n)
        w[still] = edge[still]
        want = integrate_unicycle(pose, v, w, dt).tobytes()
        vw = np.stack([v, w])  # the commands as FreeStep leaves them: rows of one array
        for given in [(v, w), (vw[0], vw[1], vw)]:
            buf = pose.copy()
            arc = ArcStep(buf, dt)
            np.cos(buf[:, 2], out=arc.cos_th)  # as FreeStep leaves them
            np.sin(buf[:, 2], out=arc.sin_th)
            arc(*given)
            assert buf.tobytes() == want, (case, len(given))


def test_free_step_equals_formation_step_and_declines_at_the_edge_of_range():
    """Random formations, and a body a few ulps either side of R from a robot:
    FreeStep gives formation_step's commands and ArcStep integrate_unicycle's
    poses bit for bit, and FreeStep declines every step where repulsion finds
    a pair within R (its cheap bound may decline a few more, never fewer)."""
    from zenform.law.control import ControlParams, FreeStep, FreezeState, PairSet, formation_step
    from zenform.law.kinematics import ArcStep, integrate_unicycle

    rng = np.random.default_rng(3)
    taken = declined = 0
    for case in range(600):
        pose, bodies, pairs, r, R = _free_case(rng)
        n = pose.shape[0]
        if case % 2:  # robot 0 at R of body j, ± a few ulps
            j = int(rng.integers(1, bodies.shape[0]))
            a = rng.uniform(-np.pi, np.pi)
            dist = R[j] * (1.0 + float(rng.integers(-8, 9)) * 2.0**-52)
            bodies[0] = pose[0, :2] = bodies[j] + dist * np.array([np.cos(a), np.sin(a)])
        if case % 3 == 0:  # a neighbour list, not every pair: the take() path
            keep = rng.random(pairs.pi.shape[0]) < 0.5
            keep |= pairs.pi == 0
            pairs = PairSet.build(pairs.pi[keep], pairs.pj[keep], r, R)
        p = ControlParams(
            v_t=float(rng.choice([0.01, 5.0])),  # 5 m/s: Assumption 3 acts
            v_max=float(rng.choice([np.inf, 0.3])),
            w_max=float(rng.choice([np.inf, 0.3])),
            c2=float(rng.choice([0.5, 1e3])),  # 1e3: beyond the bases' bound
        )
        live = pose + rng.normal(0, 2, pose.shape)
        t, v_l, w_l = float(rng.uniform(0, 10)), float(rng.normal()), float(rng.normal())
        _, _, v, w = formation_step(
            pose, bodies, pairs, live, v_l, w_l, FreezeState.initial(n), t, p
        )
        buf = pose.copy()
        arc = ArcStep(buf, 0.01)
        free = FreeStep(buf, p, arc.cos_th, arc.sin_th)
        near = (np.hypot(*(pose[pairs.pi, :2] - bodies[pairs.pj]).T) < pairs.R).any()
        if not free(bodies, pairs, live, v_l, w_l, t):
            declined += 1
            continue
        assert not near
        taken += 1
        assert free.v.tobytes() == v.tobytes() and free.w.tobytes() == w.tobytes()
        arc(free.v, free.w, free.vw if case % 2 else None)  # as the reference loop does
        assert buf.tobytes() == integrate_unicycle(pose, v, w, 0.01).tobytes()
    assert taken > 200 and declined > 100


def test_trajectory_npz_is_what_numpy_reads_and_deflated_only_where_it_pays(tmp_path):
    """trajectory.npz written from the arrays' own bytes, a piece at a time:
    np.load gives back every array (a strided view, an empty run and flags
    included), and the noisy floats are stored while the references are deflated."""
    import zipfile

    sc = parse_scenario(small_raw(n=3, duration=30.0))
    tr = simulate(sc)
    every_other = Trajectory(**{f: getattr(tr, f)[::2] for f in Trajectory.FIELDS})
    for i, run in enumerate([tr, every_other, Trajectory.empty(0, 3)]):
        path = tmp_path / f"t{i}.npz"
        run.save(path)
        with np.load(path) as back:
            assert sorted(back.files) == sorted(Trajectory.FIELDS)
            for f in Trajectory.FIELDS:
                a = getattr(run, f)
                assert back[f].dtype == a.dtype and np.array_equal(back[f], a, equal_nan=True), f
    with zipfile.ZipFile(tmp_path / "t0.npz") as zf:
        kinds = {i.filename: i.compress_type for i in zf.infolist()}
    assert kinds["pose.npy"] == kinds["v.npy"] == zipfile.ZIP_STORED
    assert kinds["desired.npy"] == kinds["frozen.npy"] == zipfile.ZIP_DEFLATED


def test_trajectory_npz_holds_the_entries_write_array_made(tmp_path):
    """Entries of several of trajectory.npz's 1 MB writes: the same bytes as
    np.lib.format.write_array's, stored or deflated at level 1 as before
    (their sizes, compressed sizes and CRCs); an object array is refused, as
    write_array(allow_pickle=False) refused it."""
    import io
    import zipfile
    import zlib

    rng = np.random.default_rng(5)
    k, n = 60_000, 3  # pose: 4.3 MB, five writes
    tr = Trajectory.empty(k, n)
    tr.t[:] = np.arange(k) * 0.01
    tr.pose[:] = rng.normal(0.0, 5.0, tr.pose.shape)
    tr.desired[:] = np.round(tr.pose, 1)  # deflates well
    tr.v[:], tr.w[:] = rng.normal(size=(k, n)), rng.normal(size=(k, n))
    tr.frozen[:] = rng.random((k, n)) < 0.01
    tr.leader[:] = np.cumsum(np.full((k, 3), 0.01), axis=0)
    tr.save(tmp_path / "new.npz")
    with zipfile.ZipFile(tmp_path / "old.npz", "w", allowZip64=True) as zf:
        for f in Trajectory.FIELDS:  # what the save did before it wrote unbuffered
            buf = io.BytesIO()
            np.lib.format.write_array(buf, getattr(tr, f), allow_pickle=False)
            data = buf.getvalue()
            pays = len(zlib.compress(data[:65536], 1)) < 0.7 * len(data[:65536])
            kind = zipfile.ZIP_DEFLATED if pays else zipfile.ZIP_STORED
            zf.writestr(f"{f}.npy", data, compress_type=kind, compresslevel=1 if pays else None)

    def entries(path):
        with zipfile.ZipFile(path) as zf:
            return [
                (i.filename, i.compress_type, i.file_size, i.compress_size, i.CRC)
                for i in zf.infolist()
            ]

    new, old = entries(tmp_path / "new.npz"), entries(tmp_path / "old.npz")
    assert new == old
    assert {e[0]: e[1] for e in new}["desired.npy"] == zipfile.ZIP_DEFLATED
    assert max(e[2] for e in new) > 4 << 20
    bad = Trajectory.empty(2, 1)
    bad.v = np.array([[None], [1.0]], dtype=object)
    with pytest.raises(ValueError, match="object"):
        bad.save(tmp_path / "bad.npz")
