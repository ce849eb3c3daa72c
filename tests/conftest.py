"""Fixtures shared by several test modules."""

import numba
import pytest


@pytest.fixture
def threads(monkeypatch):
    """Set the thread count the threaded kernels read (``numba.get_num_threads()``),
    beyond the machine's cores too (the threads are Python threads)."""

    def set_count(t):
        monkeypatch.setattr(numba, "get_num_threads", lambda: t)

    return set_count
