import io

from diagd.views.progress import Progress


class Tty(io.StringIO):
    def isatty(self):
        return True


def test_quiet_when_not_a_terminal():
    s = io.StringIO()
    with Progress(100, "work", stream=s) as p:
        for i in range(100):
            p.update(i + 1)
    assert s.getvalue() == ""


def test_draws_on_a_terminal_and_clears():
    s = Tty()
    with Progress(10, "replay", unit="frames", stream=s) as p:
        p.update(10)
    out = s.getvalue()
    assert "replay [" in out and "10/10 frames" in out and out.endswith("\r\033[K")
