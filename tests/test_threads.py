"""dhmlite.threads: torch's thread pool for a block, and independent jobs on Python threads."""

from __future__ import annotations

import threading

import torch

from dhmlite.threads import thread_map, torch_threads


def test_torch_threads_sets_and_restores_the_pool():
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_thread_map_keeps_the_order_and_runs_torch_on_one_thread():
    seen = []

    def job(x):
        seen.append((threading.get_ident(), torch.get_num_threads()))
        return x * x

    before = torch.get_num_threads()
    assert thread_map(job, range(20), 2) == [x * x for x in range(20)]
    assert {n for _, n in seen} == {1}  # torch on one thread while the jobs ran
    assert threading.get_ident() not in {t for t, _ in seen}  # on the pool's threads
    assert torch.get_num_threads() == before
    seen.clear()
    assert thread_map(job, [3], 2) == [9] and seen == [(threading.get_ident(), before)]  # one job: the plain call
    assert thread_map(job, range(3), 1) == [0, 1, 4]
