"""A pytest plugin for measuring where the suite's time goes on a busy machine, where wall
clock says little: with ARMTRACK_TEST_CPU=1 (tests/conftest.py loads it) it prints the CPU
seconds of each test's setup, call and teardown (this process's, plus those of the child
processes reaped meanwhile: `armtrack` subprocesses, camera and server processes) beside their
wall seconds, the 30 largest, and the file's totals. Tests only: it changes nothing measured."""

from __future__ import annotations

import resource
import time

import pytest

_rows: list[tuple[float, float, str, str]] = []  # (cpu s, wall s, phase, node id)


def _cpu() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _measured(phase: str):
    @pytest.hookimpl(hookwrapper=True)
    def hook(item, *args):
        c0, w0 = _cpu(), time.monotonic()
        yield
        _rows.append((_cpu() - c0, time.monotonic() - w0, phase, item.nodeid))
    return hook


pytest_runtest_setup = _measured("setup")
pytest_runtest_call = _measured("call")
pytest_runtest_teardown = _measured("teardown")


def pytest_terminal_summary(terminalreporter):
    tr = terminalreporter
    tr.section("CPU seconds (this process and reaped children) / wall seconds")
    for cpu, wall, phase, node in sorted(_rows, reverse=True)[:30]:
        tr.write_line(f"{cpu:8.2f} cpu {wall:8.2f} wall  {phase:8s} {node}")
    files: dict[str, list[float]] = {}
    for cpu, wall, _, node in _rows:
        f = files.setdefault(node.split("::")[0], [0.0, 0.0])
        f[0] += cpu
        f[1] += wall
    for name, (cpu, wall) in sorted(files.items(), key=lambda kv: -kv[1][0]):
        tr.write_line(f"{cpu:8.2f} cpu {wall:8.2f} wall  total    {name}")
