"""The edge outbox keeps every unacknowledged fragment, spilling to disk past its memory bound."""

from __future__ import annotations

from pathlib import Path

from services.outbox import Outbox


def test_spills_oldest_past_the_bound_and_reads_back(tmp_path: Path) -> None:
    box = Outbox(memory_limit_bytes=2500, spill_dir=tmp_path / "spill")
    payloads = {i: bytes([i]) * 1000 for i in range(5)}
    for i, p in payloads.items():
        box.add(i, f"k/{i}", p, now=float(i))
    assert box.memory_bytes <= 2500
    assert box.spilled() == 3 and box.spilled_total == 3
    assert sorted(p.name for p in (tmp_path / "spill").iterdir()) == [f"{i:08d}.frag" for i in range(3)]
    for i, p in payloads.items():
        assert box.payload(i) == p  # from memory or from disk, byte for byte
    assert len(box) == 5


def test_ack_removes_item_and_its_file(tmp_path: Path) -> None:
    box = Outbox(memory_limit_bytes=0, spill_dir=tmp_path)
    box.add(7, "k/7", b"x" * 10, now=0.0)
    assert (tmp_path / "00000007.frag").exists()
    assert box.ack(7) is not None
    assert not (tmp_path / "00000007.frag").exists()
    assert box.ack(7) is None and len(box) == 0 and box.payload(7) is None


def test_due_and_mark_sent(tmp_path: Path) -> None:
    box = Outbox(memory_limit_bytes=10**6, spill_dir=tmp_path)
    box.add(1, "k/1", b"a", now=0.0)
    box.add(2, "k/2", b"b", now=5.0)
    assert box.due(now=6.0, timeout_s=2.0) == [(1, "k/1")]
    box.mark_sent(1, now=6.0)
    assert box.due(now=7.0, timeout_s=2.0) == [(2, "k/2")]
    assert box.memory_bytes == 2


def test_resend_wait_doubles_per_attempt_up_to_the_cap(tmp_path: Path) -> None:
    box = Outbox(memory_limit_bytes=10**6, spill_dir=tmp_path)
    box.add(1, "k/1", b"a", now=0.0)
    sent = 0.0
    for wait in (2.0, 4.0, 8.0, 8.0, 8.0):  # 2 s, doubled per attempt, capped at 8 s
        assert not box.due(now=sent + wait - 0.01, timeout_s=2.0, max_timeout_s=8.0)
        assert box.due(now=sent + wait, timeout_s=2.0, max_timeout_s=8.0) == [(1, "k/1")]
        sent += wait
        box.mark_sent(1, now=sent)
    # Without a cap the wait stays at the timeout (the old behaviour).
    assert box.due(now=sent + 2.0, timeout_s=2.0) == [(1, "k/1")]


def test_a_seq_added_again_replaces_the_first_copy(tmp_path: Path) -> None:
    box = Outbox(memory_limit_bytes=1500, spill_dir=tmp_path)
    box.add(3, "k/3", b"a" * 1000, now=0.0)
    box.add(3, "k/3", b"b" * 1000, now=1.0)  # counted once, not twice: nothing spilled
    assert box.memory_bytes == 1000 and box.spilled() == 0 and box.payload(3) == b"b" * 1000
    box.add(4, "k/4", b"c" * 1000, now=2.0)  # past the bound: 3 goes to disk
    box.add(3, "k/3", b"d" * 10, now=3.0)  # its spill file released, the new copy in memory
    assert box.spilled() == 0 and not list(tmp_path.iterdir()) and box.memory_bytes == 1010
    assert len(box) == 2 and box.payload(3) == b"d" * 10
