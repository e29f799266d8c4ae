"""The fast path's session boost (services.priority): when it changes the session's nice, and
that the kernel takes it where it can."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from services.priority import SessionBoost


def _files(tmp_path: Path, enabled: str = "1", line: str = "/autogroup-7 nice 0\n") -> tuple[Path, Path]:
    flag, group = tmp_path / "enabled", tmp_path / "autogroup"
    flag.write_text(enabled + "\n")
    group.write_text(line)
    return flag, group


def test_first_in_raises_and_last_out_restores(tmp_path: Path) -> None:
    flag, group = _files(tmp_path, line="/autogroup-7 nice 2\n")
    boost = SessionBoost(-10, autogroup=group, enabled_flag=flag, own_session=True)
    assert boost.active, boost.reason
    seen: list[str] = []
    inside = threading.Barrier(2)
    leave = threading.Event()

    def holder() -> None:
        with boost:
            inside.wait()
            leave.wait(5)

    t = threading.Thread(target=holder)
    t.start()
    inside.wait()
    seen.append(group.read_text().strip())  # the other thread holds it
    with boost:  # nested from a second thread: no write
        seen.append(group.read_text().strip())
    seen.append(group.read_text().strip())  # still held by the first thread
    leave.set()
    t.join()
    assert seen == ["-10", "-10", "-10"]
    assert group.read_text().strip() == "2"  # the value that was there, not 0
    assert boost.writes == 2


@pytest.mark.parametrize(
    ("enabled", "own", "line", "why"),
    [
        ("0", True, "/autogroup-7 nice 0\n", "off"),
        ("1", False, "/autogroup-7 nice 0\n", "own session"),
        ("1", True, "/autogroup-7 nice -12\n", "already"),
        ("1", True, "garbage\n", "no autogroup"),
        ("1", None, "/autogroup-7 nice 0\n", "not asked for"),
    ],
)
def test_does_nothing_where_it_should_not(
    tmp_path: Path, enabled: str, own: bool, line: str, why: str
) -> None:
    flag, group = _files(tmp_path, enabled, line)
    if own is None:  # asked not to
        boost = SessionBoost(-10, autogroup=group, enabled_flag=flag, own_session=True, wanted=False)
    else:
        boost = SessionBoost(-10, autogroup=group, enabled_flag=flag, own_session=own)
    assert not boost.active
    assert why in boost.reason
    with boost:
        assert group.read_text() == line
    assert boost.writes == 0


def test_a_refused_write_turns_it_off_quietly(tmp_path: Path) -> None:
    flag, group = _files(tmp_path)
    boost = SessionBoost(
        -10, autogroup=tmp_path / "missing-dir" / "autogroup", enabled_flag=flag, own_session=True
    )
    assert not boost.active  # unreadable: never starts
    boost = SessionBoost(-10, autogroup=group, enabled_flag=flag, own_session=True)
    group.chmod(0o444)
    try:
        if os.access(group, os.W_OK):  # root writes read-only files: make the path a directory
            group.chmod(0o644)
            group.unlink()
            group.mkdir()
        with boost:  # the write fails: no exception, inactive from then on
            pass
        assert not boost.active
        assert "not permitted" in boost.reason
    finally:
        if group.is_file():
            group.chmod(0o644)


def test_bad_nice_is_refused() -> None:
    with pytest.raises(ValueError, match="nice"):
        SessionBoost(-21)


def _autogroup_usable() -> str | None:
    try:
        if Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() != "1":
            return "autogroup scheduling is off on this kernel"
        Path("/proc/self/autogroup").read_text()
    except OSError:
        return "this kernel has no autogroup"
    if os.geteuid() != 0:
        return "raising a session's priority needs root (CAP_SYS_NICE)"
    return None


@pytest.mark.skipif(_autogroup_usable() is not None, reason=str(_autogroup_usable()))
def test_the_kernel_takes_the_session_nice() -> None:
    """In a process that leads its own session (as the orchestrator starts nodes), the boost
    changes what /proc/self/autogroup reports, and puts it back."""
    code = textwrap.dedent(
        """
        from pathlib import Path
        from services.priority import SessionBoost
        read = lambda: Path("/proc/self/autogroup").read_text().split()[-1]
        b = SessionBoost(-5)
        before = read()
        with b:
            inside = read()
        print(b.active, before, inside, read())
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        start_new_session=True,
        cwd=Path(__file__).resolve().parents[1],
        timeout=60,
    ).stdout.split()
    assert out == ["True", "0", "-5", "0"]
