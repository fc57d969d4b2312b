"""The progress line: drawn on a terminal (a pseudo-terminal here), silent on anything else."""
import io
import os
import pty
import select

import pytest

from mems_ilc_ros.progress import Progress, format_duration


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _read_all(fd) -> str:
    out = b""
    while select.select([fd], [], [], 0.2)[0]:
        try:
            chunk = os.read(fd, 4096)
        except OSError:  # the other end closed
            break
        if not chunk:
            break
        out += chunk
    return out.decode()


def test_on_a_terminal_it_shows_done_total_elapsed_and_time_left():
    master, slave = pty.openpty()
    tty = os.fdopen(slave, "w")
    try:
        clock = FakeClock()
        bar = Progress(total=10, label="paper", stream=tty, clock=clock, min_interval_s=0.0)
        assert bar.enabled
        with bar:
            clock.t += 6.0
            bar.update(3, note="D seed 0")
            first = _read_all(master)
            clock.t += 2.0
            bar.advance(note="D seed 1")
            second = _read_all(master)
            clock.t += 62.0
            bar.update(10)
        last = _read_all(master)
    finally:
        tty.close()
        os.close(master)
    # 3 of 10 after 6 s: 2 s per trial, 7 left -> 14 s
    assert "3/10" in first and "elapsed 0:06" in first and "left 0:14" in first and "D seed 0" in first
    assert first.count("\r") >= 2  # redrawn in place, not one line per update
    # 4 of 10 after 8 s: 2 s per trial, 6 left -> 12 s
    assert "4/10" in second and "elapsed 0:08" in second and "left 0:12" in second and "D seed 1" in second
    assert "10/10" in last and "elapsed 1:10" in last and "left 0:00" in last
    assert last.endswith("\r\n") or last.endswith("\n")  # the line is ended when done


def test_before_the_first_unit_the_time_left_is_unknown():
    master, slave = pty.openpty()
    tty = os.fdopen(slave, "w")
    try:
        bar = Progress(total=4, stream=tty, clock=FakeClock())
        bar.update(0)
        assert bar.eta_s() is None
        assert "0/4" in bar.line() and "left --:--" in bar.line()
    finally:
        tty.close()
        os.close(master)


def test_redraws_are_throttled_but_the_last_unit_always_shows():
    master, slave = pty.openpty()
    tty = os.fdopen(slave, "w")
    try:
        clock = FakeClock()
        bar = Progress(total=100, stream=tty, clock=clock, min_interval_s=1.0)
        bar.update(1)
        for i in range(2, 100):  # no time passes: none of these is drawn
            bar.update(i)
        middle = _read_all(master)
        bar.update(100)
        end = _read_all(master)
    finally:
        tty.close()
        os.close(master)
    assert "1/100" in middle and "50/100" not in middle and "99/100" not in middle
    assert "100/100" in end


def test_echo_puts_a_line_above_the_progress_line():
    master, slave = pty.openpty()
    tty = os.fdopen(slave, "w")
    try:
        bar = Progress(total=2, stream=tty, clock=FakeClock(), min_interval_s=0.0)
        bar.update(1)
        bar.echo("trial   1/2  rms10 0.300 um", file=tty)
        out = _read_all(master)
    finally:
        tty.close()
        os.close(master)
    erase = out.index("\x1b[K", out.index("1/2"))
    assert out.index("trial   1/2") > erase  # the progress line was erased first
    assert out.rindex("1/2  elapsed") > out.index("trial   1/2")  # and drawn again below


@pytest.mark.parametrize("kind", ["stringio", "pipe", "file"])
def test_quiet_when_the_stream_is_not_a_terminal(kind, tmp_path):
    if kind == "stringio":
        stream = io.StringIO()
    elif kind == "pipe":
        r, w = os.pipe()
        stream = os.fdopen(w, "w")
    else:
        stream = open(tmp_path / "log.txt", "w")
    clock = FakeClock()
    with Progress(total=3, stream=stream, clock=clock, min_interval_s=0.0) as bar:
        assert not bar.enabled
        for _ in range(3):
            clock.t += 1.0
            bar.advance(note="x")
        bar.echo("a line", file=io.StringIO())
        assert bar.eta_s() == 0.0 and bar.done == 3  # it still counts, it only does not draw
    if kind == "stringio":
        assert stream.getvalue() == ""
    elif kind == "pipe":
        stream.close()
        assert os.read(r, 100) == b""
        os.close(r)
    else:
        stream.close()
        assert (tmp_path / "log.txt").read_text() == ""


def test_a_closed_stream_is_not_a_terminal_and_raises_nothing():
    stream = io.StringIO()
    stream.close()
    bar = Progress(total=2, stream=stream)
    bar.advance()
    bar.close()
    assert not bar.enabled


def test_bad_totals_and_counts_are_refused():
    with pytest.raises(ValueError, match="whole number"):
        Progress(total=0, stream=io.StringIO())
    with pytest.raises(ValueError, match="whole number"):
        Progress(total=2.5, stream=io.StringIO())
    bar = Progress(total=3, stream=io.StringIO())
    with pytest.raises(ValueError, match="outside 0..3"):
        bar.update(4)
    assert bar.done == 0  # the refused count left the old one


@pytest.mark.parametrize("seconds, text", [(0, "0:00"), (59.4, "0:59"), (61, "1:01"), (3600, "1:00:00"),
                                           (3725, "1:02:05"), (None, "--:--"), (float("nan"), "--:--"),
                                           (float("inf"), "--:--"), (-1, "--:--")])
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text
