"""The plant's checkpoint writer keeps the disk off the control loop: a write that blocks
(as an os.replace on ext4 does under other disk traffic) must not block the loop's
submit; the newest document wins and is on disk after close."""
import json
import threading

from plant.checkpoint import Writer


def test_a_blocked_write_does_not_block_submit_and_the_newest_wins(tmp_path):
    entered, release = threading.Event(), threading.Event()
    seen = []

    def slow_write(path, data):
        seen.append(json.loads(data))
        entered.set()
        assert release.wait(10)
        path.write_bytes(data)

    w = Writer(tmp_path / "cp.json", write=slow_write)
    w.submit(json.dumps({"k": 0}).encode())
    assert entered.wait(10)                     # the writer is now stuck in the disk
    for k in range(1, 6):                       # the loop goes on: these return at once
        w.submit(json.dumps({"k": k}).encode())
    assert not release.is_set()
    release.set()
    w.close()
    assert json.loads((tmp_path / "cp.json").read_text()) == {"k": 5}
    assert [d["k"] for d in seen] == [0, 5]
    assert w.counters() == {"checkpoint_writes": 2, "checkpoint_superseded": 4,
                            "checkpoint_errors": 0}


def test_a_failing_disk_is_counted_not_raised(tmp_path):
    def broken(path, data):
        raise OSError("no space left on device")

    w = Writer(tmp_path / "cp.json", write=broken)
    w.submit(b"{}")
    w.close(10)
    assert not w._thread.is_alive()             # the failed write did not hang it
    assert w.counters()["checkpoint_errors"] == 1
    assert not (tmp_path / "cp.json").exists()
