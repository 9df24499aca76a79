"""The stderr progress line: in place on a terminal, at most every 10 % in a log."""

from __future__ import annotations

import io

from autonomy.progress import Progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_log_gets_at_most_one_line_per_10_percent():
    log = io.StringIO()
    p = Progress("run", log)
    for k in range(2001):
        p(k / 2000, f"t={k}")
    lines = log.getvalue().splitlines()
    assert len(lines) == 11
    assert lines[0].startswith("run: 0%") and lines[-1].startswith("run: 100%")
    assert "\r" not in log.getvalue()


def test_terminal_line_is_redrawn_in_place_and_ended():
    term = _Terminal()
    p = Progress("run", term)
    for k in range(501):
        p(k / 500)
    text = term.getvalue()
    assert text.count("\r") == 101 and text.endswith("\n") and text.count("\n") == 1
    stopped = _Terminal()
    q = Progress("run", stopped)
    q(0.42)
    q.close()
    assert stopped.getvalue().endswith("\n") and "42%" in stopped.getvalue()
