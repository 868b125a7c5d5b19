"""Shared pytest set-up.

`make test` runs two pytest workers on a 2-core machine; one torch thread per worker avoids the
oversubscription that makes every torch op several times slower.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
