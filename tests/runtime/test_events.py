import json
import threading

from diagd.runtime.events import EventLog


def test_events_are_json_lines_flushed_immediately(tmp_path):
    p = tmp_path / "ev" / "events.jsonl"
    log = EventLog(p)
    log.emit("detection", 1.25, sample=3, residuals=(0.1, 0.2, 0.3))
    # readable before close: a crash right now loses nothing
    rec = json.loads(p.read_text().splitlines()[0])
    assert rec == {"event": "detection", "time_s": 1.25, "sample": 3, "residuals": [0.1, 0.2, 0.3]}
    log.close()


def test_concurrent_emitters_do_not_interleave(tmp_path):
    p = tmp_path / "events.jsonl"
    log = EventLog(p)

    def worker(i):
        for k in range(200):
            log.emit("x", k, worker=i, pad="y" * 200)

    ts = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    log.close()
    lines = p.read_text().splitlines()
    assert len(lines) == 800 and all(json.loads(s)["event"] == "x" for s in lines)
    assert log.counts["x"] == 800
