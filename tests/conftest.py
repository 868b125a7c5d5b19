"""Shared pytest set-up.

`make test` runs two pytest workers on a 2-core machine; one torch thread per worker avoids the
oversubscription that makes every torch op several times slower.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module, restored afterwards (a test that runs a CLI entry point may have
    changed it). Small batches on a shared 2-core machine: one thread is ~10x faster than two. Use with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
