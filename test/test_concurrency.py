"""PairRunner: the two halves of a pair, side by side on two threads, give what one-after-the-other gives."""
from __future__ import annotations

import threading

import pytest
import torch

from flat_ros.utils.concurrency import PairRunner, intra_op_threads, usable_cores


def test_parallel_runner_uses_a_second_thread_and_keeps_the_order():
    runner = PairRunner(parallel=True)
    both_inside = threading.Barrier(2, timeout=10)   # passes only if the two calls really run at the same time

    def work(tag: str) -> tuple[str, str]:
        both_inside.wait()
        return tag, threading.current_thread().name

    (first, thread_a), (second, thread_b) = runner.both(work, ("a",), ("b",))
    assert (first, second) == ("a", "b") and thread_a != thread_b and thread_b.startswith("flat-pair")
    runner.close()
    assert not runner.parallel and runner.both(lambda x: x * 2, (1,), (2,)) == (2, 4)


def test_worker_inherits_the_callers_inference_and_grad_mode():
    runner = PairRunner(parallel=True)

    def modes() -> tuple[bool, bool]:
        return torch.is_inference_mode_enabled(), torch.is_grad_enabled()

    with torch.inference_mode():
        assert runner.both(modes, (), ()) == ((True, False), (True, False))
    with torch.no_grad():
        assert runner.both(modes, (), ()) == ((False, False), (False, False))
    assert runner.both(modes, (), ()) == ((False, True), (False, True))
    weight = torch.ones(3, requires_grad=True)
    out_a, out_b = runner.both(lambda x: (weight * x).sum(), (torch.ones(3),), (torch.full((3,), 2.0),))
    (out_a + out_b).backward()
    assert torch.equal(weight.grad, torch.full((3,), 3.0))    # the graph built on the worker thread is complete
    runner.close()


def test_nested_calls_do_not_deadlock():
    runner = PairRunner(parallel=True)

    def outer(tag: str) -> tuple[str, str]:
        return runner.both(lambda x: tag + x, ("1",), ("2",))

    assert runner.both(outer, ("a",), ("b",)) == (("a1", "a2"), ("b1", "b2"))
    runner.close()


@pytest.mark.parametrize("failing", ["a", "b"])
def test_an_error_of_either_half_reaches_the_caller(failing):
    runner = PairRunner(parallel=True)

    def work(tag: str) -> str:
        if tag == failing:
            raise ValueError(f"half {tag} failed")
        return tag

    with pytest.raises(ValueError, match=f"half {failing} failed"):
        runner.both(work, ("a",), ("b",))
    assert runner.both(str.upper, ("a",), ("b",)) == ("A", "B")    # still usable afterwards
    runner.close()


def test_intra_op_threads_is_restored():
    before = torch.get_num_threads()
    with intra_op_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError):
        with intra_op_threads(1):
            raise RuntimeError("boom")
    assert torch.get_num_threads() == before
    with intra_op_threads(None):
        assert torch.get_num_threads() == before
    assert usable_cores() >= 1
