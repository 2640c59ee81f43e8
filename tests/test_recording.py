import json
import os
import subprocess
import sys
import textwrap

import numpy as np

from zenform.outputs.recording import Recorder, load_record, read_events


def _row(n, k):
    pose = np.full((n, 3), float(k))
    return dict(
        t=k * 0.1,
        pose=pose,
        desired=pose + 1,
        v=np.full(n, k),
        w=np.zeros(n),
        frozen=np.arange(n) == k % n,
        leader=np.array([k, 0.0, 0.0]),
    )


def test_chunks_round_trip(tmp_path):
    rec = Recorder(tmp_path, n=3, chunk=4)
    for k in range(10):
        rec.append(**_row(3, k))
    rec.event(0.5, "fault", what="kill", robot=2)
    rec.close()
    tr, bad = load_record(tmp_path)
    assert bad == 0 and tr.t.shape == (10,) and tr.pose.shape == (10, 3, 3)
    assert np.allclose(tr.t, np.arange(10) * 0.1) and tr.frozen[4].tolist() == [False, True, False]
    assert read_events(tmp_path) == [
        {
            "t": 0.5,
            "wall": read_events(tmp_path)[0]["wall"],
            "kind": "fault",
            "what": "kill",
            "robot": 2,
        }
    ]


def test_a_killed_writer_leaves_a_readable_prefix(tmp_path):
    # a child process records forever; SIGKILL it mid-run and read what it left
    code = textwrap.dedent(f"""
        import numpy as np, sys, time
        from zenform.outputs.recording import Recorder
        rec = Recorder({str(tmp_path)!r}, n=2, chunk=5)
        k = 0
        while True:
            rec.append(t=k * 0.01, pose=np.zeros((2, 3)), desired=np.zeros((2, 3)),
                       v=np.zeros(2), w=np.zeros(2), frozen=np.zeros(2, bool), leader=np.zeros(3))
            rec.event(k * 0.01, "tick", k=k)
            if k == 40:
                print("ready", flush=True)
            k += 1
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
    finally:
        p.kill()
        p.wait(timeout=10)
    tr, bad = load_record(tmp_path)
    assert bad == 0
    assert tr.t.size >= 40 and tr.t.size % 5 == 0  # only whole chunks
    assert np.allclose(np.diff(tr.t), 0.01)
    assert not [f for f in os.listdir(tmp_path / "record") if not f.startswith(("chunk", "."))]
    events = read_events(tmp_path)  # a torn last line is skipped, never an error
    assert len(events) >= 40 and all(e["kind"] == "tick" for e in events)


def test_corrupt_chunk_is_counted_not_fatal(tmp_path):
    rec = Recorder(tmp_path, n=1, chunk=2)
    for k in range(4):
        rec.append(**_row(1, k))
    rec.close()
    (tmp_path / "record" / "chunk-000001.npz").write_bytes(b"garbage")
    (tmp_path / "events.jsonl").write_text('{"t": 1, "kind": "x"}\n{"t": 2, "ki')
    tr, bad = load_record(tmp_path)
    assert bad == 1 and tr.t.size == 2
    assert [e["kind"] for e in read_events(tmp_path)] == ["x"]
    json.dumps(read_events(tmp_path))


def test_gaps_of_damaged_chunks_first_middle_and_last(tmp_path):
    from zenform.outputs.recording import read_record

    rec = Recorder(tmp_path, n=1, chunk=2)
    for k in range(10):  # t = 0, 0.1, … 0.9 in 5 chunks
        rec.append(**_row(1, k))
    rec.close()
    for seq in (0, 2, 3, 4):  # chunk 1 stays: 2 and 3 form one gap, 4 ends the record
        (tmp_path / "record" / f"chunk-00000{seq}.npz").write_bytes(b"PK\x03\x04 cut")
    tr, gaps = read_record(tmp_path)
    assert np.allclose(tr.t, [0.2, 0.3])
    assert [g.chunks for g in gaps] == [
        ("chunk-000000.npz",),
        ("chunk-000002.npz", "chunk-000003.npz", "chunk-000004.npz"),
    ]
    assert [g.samples for g in gaps] == [2, 6]  # the last: whole chunks, as readable ones hold
    assert np.allclose([[g.t0, g.t1] for g in gaps], [[0.0, 0.1], [0.4, 0.9]])
    assert "6 samples missing" in gaps[1].describe()
    assert load_record(tmp_path)[1] == 4
