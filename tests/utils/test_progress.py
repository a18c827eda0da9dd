"""Progress output: a bar on a terminal, a line every 10 % or 30 s off one (CI logs)."""

import io

from tqdm.auto import tqdm

from lerobot_emma.utils.progress import LineProgress, progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_off_a_terminal_one_line_per_tenth_not_per_update():
    out = io.StringIO()
    for _ in progress(range(1000), desc="labelling", unit="traj", file=out):
        pass
    lines = out.getvalue().splitlines()
    assert len(lines) == 11  # the start, then every 100 of 1000
    assert lines[0].startswith("labelling:   0% 0/1000")
    assert lines[-1].startswith("labelling: 100% 1000/1000")
    assert "\r" not in out.getvalue()


def test_without_a_total_a_line_every_30_seconds_and_at_the_end():
    out, clock = io.StringIO(), FakeClock()
    with LineProgress(desc="building", unit="episode", file=out, clock=clock) as bar:
        for _ in range(100):
            clock.now += 1.0
            bar.update()
            bar.set_postfix(converted=bar.n, skipped=0)
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 + 3 + 1  # start, at 30, 60 and 90 s, the end (100)
    assert lines[1].startswith("building: 30episode") and "converted=29" in lines[1]
    assert lines[-1].startswith("building: 100episode") and "converted=100" in lines[-1]


def test_close_does_not_repeat_the_last_line():
    out = io.StringIO()
    bar = LineProgress(total=10, file=out)
    bar.update(10)
    bar.close()
    bar.close()
    assert len(out.getvalue().splitlines()) == 2


def test_a_terminal_gets_tqdm_and_disable_prints_nothing():
    assert isinstance(progress(total=3, file=Terminal()), tqdm)
    quiet = io.StringIO()
    bar = progress(range(3), disable=True, file=quiet)
    assert list(bar) == [0, 1, 2] and quiet.getvalue() == ""
