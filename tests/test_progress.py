"""Progress bars: a line at most every few seconds off a terminal, tqdm's own bar on one."""

import io
import time

from jpg import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_off_a_terminal_a_bar_writes_few_lines(monkeypatch):
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.2)
    log = io.StringIO()
    b = progress.bar(total=2000, desc="work", file=log)
    t0 = time.perf_counter()
    for i in range(2000):
        b.update(1)
        b.set_postfix(i=i)  # must not force a refresh of its own
        time.sleep(0.0003)
    b.close()
    seconds = time.perf_counter() - t0
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and "\x1b" not in log.getvalue()
    assert all(line.startswith("work") for line in lines)
    # the first line, one per interval, the last: far fewer than the 2,000 updates
    assert 2 <= len(lines) <= seconds / 0.2 + 3
    assert "2000/2000" in lines[-1]


def test_on_a_terminal_the_bar_redraws_in_place():
    tty = _Tty()
    b = progress.bar(total=50, desc="work", file=tty, mininterval=0)
    for _ in range(50):
        b.update(1)
    b.close()
    assert tty.getvalue().count("\r") >= 50


def test_hidden_bar_writes_nothing():
    log = io.StringIO()
    b = progress.bar(range(100), progress=False, file=log)
    assert sum(1 for _ in b) == 100
    b.close()
    assert log.getvalue() == ""
