"""Each notebook's wall time in the pytest summary (``pytest notebooks --nbval-lax``).

nbval runs every code cell of a notebook as one test item; the kernel starts in the first
item's setup and stops in the last one's teardown. These hooks add up the setup, call and
teardown durations of a notebook's items and print one line per notebook at the end.
"""

from collections import defaultdict
from pathlib import PurePosixPath

_seconds: dict[str, float] = defaultdict(float)
_cells: dict[str, int] = defaultdict(int)


def pytest_runtest_logreport(report):
    path = report.nodeid.split("::", 1)[0]
    if not path.endswith(".ipynb"):
        return
    name = PurePosixPath(path).name
    _seconds[name] += report.duration
    if report.when == "call":
        _cells[name] += 1


def pytest_terminal_summary(terminalreporter):
    if not _seconds:
        return
    tr = terminalreporter
    width = max(len("notebook"), *(len(n) for n in _seconds))
    tr.section("notebook times")
    tr.write_line(f"{'notebook':<{width}}  {'cells':>5}  {'seconds':>7}")
    for name in sorted(_seconds):
        tr.write_line(f"{name:<{width}}  {_cells[name]:>5}  {_seconds[name]:>7.1f}")
    tr.write_line(f"{'total':<{width}}  {sum(_cells.values()):>5}  {sum(_seconds.values()):>7.1f}")
