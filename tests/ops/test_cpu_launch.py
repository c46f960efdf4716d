"""adele.ops._launch.run_parallel / cpu_launch_threads: the CPU launch splitting glue."""

import threading

import pytest

from adele.ops import _launch


def test_tasks_run_concurrently_once_the_key_is_warm():
    barrier = threading.Barrier(3, timeout=10)  # passes only if the 3 tasks are in flight together
    seen = []

    def task(i):
        def run():
            barrier.wait()
            seen.append(i)
        return run

    key = ("test", "concurrent")
    _launch._WARM.add(key)
    _launch.run_parallel([task(i) for i in range(3)], key=key)
    assert sorted(seen) == [0, 1, 2]


def test_first_call_of_a_key_runs_serially_in_order():
    order = []
    key = ("test", "cold", object())
    _launch.run_parallel([lambda i=i: order.append((i, threading.get_ident())) for i in range(4)], key=key)
    assert [i for i, _ in order] == [0, 1, 2, 3]
    assert {t for _, t in order} == {threading.get_ident()}  # all on the calling thread
    assert key in _launch._WARM


def test_errors_are_raised_after_every_task_finished():
    done = []
    key = ("test", "errors")
    _launch._WARM.add(key)

    def bad():
        raise RuntimeError("part 1 failed")

    def slow():
        threading.Event().wait(0.2)
        done.append("slow")

    with pytest.raises(RuntimeError, match="part 1 failed"):
        _launch.run_parallel([lambda: done.append("first"), bad, slow], key=key)
    assert sorted(done) == ["first", "slow"]


def test_thread_count_from_environment(monkeypatch):
    monkeypatch.delenv("ADELE_CPU_LAUNCH_THREADS", raising=False)
    assert _launch.cpu_launch_threads() == 1  # opt-in
    monkeypatch.setenv("ADELE_CPU_LAUNCH_THREADS", "3")
    assert _launch.cpu_launch_threads() == 3
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv("ADELE_CPU_LAUNCH_THREADS", bad)
        with pytest.raises(ValueError, match=f"ADELE_CPU_LAUNCH_THREADS must be an integer >= 1, got '{bad}'"):
            _launch.cpu_launch_threads()

