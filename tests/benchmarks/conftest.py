"""Shared set-up of the speed benchmarks: the thread count (``P3BENCH_BENCH_THREADS``, default 2)."""

import os

import pytest
import torch


@pytest.fixture(autouse=True)
def threads():
    previous = torch.get_num_threads()
    count = int(os.environ.get("P3BENCH_BENCH_THREADS", "2"))
    torch.set_num_threads(count)
    yield count
    torch.set_num_threads(previous)
