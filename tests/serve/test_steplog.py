"""Episode boundaries and step alignment of the server's per-step log, on its own."""

import numpy as np
from serve_helpers import obs_msg

from eventsae.serve import steplog
from eventsae.serve.protocol import ObservationSpec, parse_observation
from eventsae.serve.steplog import Entry, StepLog

SPEC = ObservationSpec(64, ("proprio", "obj_pos", "goal_pos"), 4)


def request(log: StepLog, conn: int, rid: int, chunk_len: int = 2, **keys):
    parsed = parse_observation(obs_msg(rid, **keys), SPEC)
    ended, ep = log.place(conn, parsed)
    assert parsed.step is not None
    log.add(ep, Entry(parsed.step, rid, parsed, np.full((chunk_len, 4), 0.1 * rid, np.float32), 0))
    return ended, ep, parsed.step


def test_episode_boundaries_retries_and_default_steps(tmp_path, monkeypatch):
    log = StepLog(tmp_path, image_size=64, action_dim=4)
    _, ep, t = request(log, 0, 0)
    assert (ep.id, t) == (0, 0)
    assert request(log, 0, 1)[2] == 2  # no step sent: the previous step plus its chunk's length
    ended, same, t = request(log, 0, 2, step=2)  # a retry of step 2 replaces it
    assert ended is None and same is ep and t == 2 and [e.request for e in ep.entries] == [0, 2]
    ended, other, _ = request(log, 1, 3)  # another connection has its own episode
    assert ended is None and other.id == 1
    ended, new, _ = request(log, 0, 4, step=1)  # a step that goes back starts a new episode
    assert ended is ep and new.id == 2
    ended, keyed, _ = request(log, 0, 5, step=3, episode=9)  # so does another episode key
    assert ended is new and keyed.id == 3
    monkeypatch.setattr(steplog, "MAX_EPISODE_REQUESTS", 2)
    request(log, 0, 6, step=5, episode=9)
    ended, cut, _ = request(log, 0, 7, step=7, episode=9)  # cut after MAX_EPISODE_REQUESTS requests
    assert ended is keyed and cut.id == 4
    log.close_files()


def test_written_episode_ids_continue_after_those_in_the_run(tmp_path):
    log = StepLog(tmp_path, image_size=64, action_dim=4)
    _, ep, _ = request(log, 0, 0, step=0)
    request(log, 0, 1, step=2, ee_path=np.array([[0.1, 0.2, 0.3]]))
    assert log.write(ep) == 0
    log.close_files()
    again = StepLog(tmp_path, image_size=64, action_dim=4)
    assert request(again, 0, 0)[1].id == 1
    again.close_files()


def test_a_restarted_log_continues_its_ids_and_marks_lost_episodes(tmp_path):
    """What a server restarted on the run continues from: the largest ids in requests.jsonl and
    interventions.jsonl, episodes answered but never written marked incomplete (once), a cut last line ended, and
    the arms' last chunks from the log's tail."""
    log = StepLog(tmp_path, image_size=64, action_dim=4)
    _, ep, _ = request(log, 0, 0, step=0)
    assert log.write(ep) == 0
    log.line(kind="infer", connection=3, request=7, episode=0, t=0, robot="default", status="ok",
             actions=[[0.1, 0.2, 0.3, 0.4]])
    log.line(kind="infer", connection=5, request=9, episode=4, t=0, robot="robot:b", status="deadline", error="late")
    log.line(kind="infer", connection=5, request=8, episode=4, t=1, robot="robot:b", status="ok",
             actions=[[0.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5]])
    log.intervention({"id": 6, "spec": None})
    log.close_files()
    with open(log.layout.serve_requests, "a") as fh:
        fh.write('{"kind":"infer","connection":99')  # cut off by a kill: its ids count too (none is used twice)
    again = StepLog(tmp_path, image_size=64, action_dim=4)
    r = again.resumed
    assert (r.connection, r.request, r.episode, r.intervention) == (100, 10, 5, 7)
    assert r.incomplete == [4]
    assert set(r.arms) == {"default", "robot:b"} and r.arms["robot:b"].tolist() == [[0, 0, 0, 0], [0.5] * 4]
    assert again.place(0, parse_observation(obs_msg(0), SPEC))[1].id == 5
    again.close_files()
    rows = [line for line in log.layout.serve_requests.read_text().splitlines()]
    assert rows[-2] == '{"kind":"infer","connection":99' and '"status":"incomplete"' in rows[-1]
    third = StepLog(tmp_path, image_size=64, action_dim=4)
    assert third.resumed.incomplete == []  # marked once
    third.close_files()


def test_a_request_line_is_the_same_in_one_pass_and_through_the_nan_conversion():
    """The one-pass encoding of a log line writes what the NaN-to-null conversion writes; a line with a non-finite
    value (anywhere, arrays and numpy scalars included) is written with null in its place."""
    import json

    row = {"time": 1.5, "kind": "infer", "connection": 3, "actions": np.linspace(-1, 1, 8, dtype=np.float32).reshape(2, 4),
           "proprio": np.array([0.1, 0.6, 0.15, 1.0]), "t": np.int64(7), "ok": np.bool_(True), "score": np.float32(0.25),
           "governor": {"status": "ok", "reasons": [], "limited": False, "nested": (1, 2.5)}, "monitor": None}
    slow = json.dumps(steplog._jsonable(row), allow_nan=False, separators=(",", ":"))
    assert steplog._dumps(row) == slow
    assert json.loads(slow)["actions"][1][3] == 1.0 and json.loads(slow)["t"] == 7
    for bad, want in ((float("nan"), None), (np.array([1.0, np.inf]), [1.0, None]),
                      ({"y": [np.float32("nan")]}, {"y": [None]})):
        assert json.loads(steplog._dumps({"kind": "infer", "x": bad})) == {"kind": "infer", "x": want}
