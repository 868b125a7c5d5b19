"""One model shared by planners in several threads plans exactly as it does alone (issue 20: the
exact VertiCoder rollout reused one set of attention workspaces across threads)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

import vertiplan as vp

pytestmark = pytest.mark.usefixtures("one_thread")


def test_one_verticoder_shared_by_two_threads_rolls_out_as_serially():
    dyn = vp.models.load_default("verticoder")
    m = vp.terrain.generate("rock_testbed", seed=3)
    rng = np.random.default_rng(0)
    jobs = [  # the same K: both threads use workspaces of the same shape
        (
            vp.State.at_rest([0.4 + 0.2 * i, 0.65, 0.0, 0.0, 0.0, 0.1 * i]),
            torch.from_numpy(rng.uniform(-1, 1, (32, 10, 2)).astype(np.float32)),
        )
        for i in range(2)
    ]
    serial = [dyn.rollout(s, a, m) for s, a in jobs]
    results: list[list[torch.Tensor]] = [[], []]
    start = threading.Barrier(2)

    def work(i: int) -> None:
        start.wait()
        for _ in range(4):
            results[i].append(dyn.rollout(*jobs[i], m))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(2):
        assert len(results[i]) == 4
        for r in results[i]:
            assert torch.equal(r, serial[i]), float((r - serial[i]).abs().max())


def test_two_verticoder_planners_in_threads_plan_as_serially():
    dyn = vp.models.load_default("verticoder")
    m = vp.terrain.generate("rock_testbed", seed=3)
    goal = vp.Goal(2.8, 0.65)
    states = [vp.State.at_rest([0.4 + 0.3 * i, 0.65, 0.0, 0.0, 0.0, 0.0]) for i in range(2)]

    def plans(i: int) -> list[np.ndarray]:
        pl = vp.planners.make_planner("verticoder-mppi", map=m, seed=i, dynamics=dyn, K=32, H=8)
        return [pl.plan(states[i], goal).actions for _ in range(3)]

    serial = [plans(i) for i in range(2)]
    out: list[list[np.ndarray]] = [[], []]
    threads = [threading.Thread(target=lambda i=i: out[i].extend(plans(i))) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(2):
        for a, b in zip(out[i], serial[i], strict=True):
            np.testing.assert_array_equal(a, b)
