"""exo up's run logs (exo/run_logs.py): what reaches the terminal, what stays in the file."""

import os

from exo import run_logs
from exo.run_logs import ProcessLog, RunLogs, TracebackFilter

CHAINED = """\
2026-12-24T07:00:00.000Z level=INFO service=period event="loading"
Traceback (most recent call last):
  File "a.py", line 1, in <module>
    load()
ValueError: bad model

During handling of the above exception, another exception occurred:

Traceback (most recent call last):
  File "b.py", line 2, in <module>
    raise RuntimeError("cannot start")
RuntimeError: cannot start

2026-12-24T07:00:01.000Z level=INFO service=period event="after"
"""


def test_a_chained_traceback_is_one_error_its_last_and_log_lines_pass():
    f = TracebackFilter()
    passed, errors = [], []
    for line in CHAINED.splitlines():
        line_out, error = f.feed(line)
        passed += [line_out] if line_out is not None else []
        errors += [error] if error is not None else []
    assert errors == ["RuntimeError: cannot start"] and f.flush() is None
    assert [p.split(" event=")[1] for p in passed] == ['"loading"', '"after"']


def test_a_repeated_error_is_reported_once_and_a_partial_line_waits(tmp_path):
    log = ProcessLog("period", tmp_path / "period.log")
    body = "\n".join(CHAINED.splitlines()[1:12]) + "\n"
    with log.for_child() as child:
        child.write(body.encode())
        child.write(b"level=INFO half a li")
    lines, errors = log.read(ended=True)
    assert errors == ["RuntimeError: cannot start"] and lines == []
    with log.for_child() as child:  # the restart appends the rest of the line, and the same crash
        child.write(b"ne\n" + body.encode())
    lines, errors = log.read(ended=True)
    assert lines == ["level=INFO half a line"] and errors == [] and log.last_error == "RuntimeError: cannot start"
    assert log.path.read_text().count("Traceback (most recent call last):") == 4  # the file keeps every one


def test_only_the_newest_runs_are_kept(tmp_path):
    for n in range(run_logs.KEEP_RUNS + 3):
        old = tmp_path / f"exo-up-old-{n:02d}"
        old.mkdir()
        os.utime(old, (n, n))
    seen: list[tuple] = []
    logs = RunLogs(tmp_path, lambda *a: seen.append(a))
    kept = sorted(p.name for p in tmp_path.iterdir())
    assert len(kept) == run_logs.KEEP_RUNS and logs.dir.name in kept and "exo-up-old-00" not in kept
