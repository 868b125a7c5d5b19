"""Data-parallel training: 2 CPU processes (gloo on 127.0.0.1) train the same module with the library's
loop; their replicas must hold identical weights at the end, and only rank 0 writes files."""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).parent))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, tmp: str) -> None:
    # the same environment torchrun sets up
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        WORLD_SIZE=str(world),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
    )
    torch.set_num_threads(1)
    import torch.distributed as dist
    from _train_toy import SyntheticWindows, ToyModel

    from vertiplan.models.train import TrainConfig, fit

    torch.manual_seed(rank)  # different initialisations: DDP must broadcast rank 0's weights
    model = ToyModel()
    cfg = TrainConfig(epochs=2, batch_size=32, lr=3e-3, seed=0, device="cpu", amp="off", progress=False)
    res = fit(model, SyntheticWindows(256), Path(tmp) / "out", cfg, stage="toy")
    params = {k: v.detach().clone() for k, v in model.named_parameters()}
    save_file(params, str(Path(tmp) / f"rank{rank}.safetensors"))
    with open(Path(tmp) / f"rank{rank}.loss", "w") as f:
        f.write(f"{res.epoch_losses[0]} {res.epoch_losses[-1]} {res.steps}")
    dist.destroy_process_group()


def test_two_process_ddp_replicas_agree(tmp_path):
    world = 2
    mp.spawn(_worker, args=(world, _free_port(), str(tmp_path)), nprocs=world, join=True)
    w0 = load_file(str(tmp_path / "rank0.safetensors"))
    w1 = load_file(str(tmp_path / "rank1.safetensors"))
    assert w0.keys() == w1.keys() and len(w0) > 0
    for k in w0:
        assert torch.equal(w0[k], w1[k]), f"replicas differ in {k}"
    # the weights moved away from rank 0's initialisation (training happened) ...
    torch.manual_seed(0)
    from _train_toy import ToyModel

    init = dict(ToyModel().named_parameters())
    assert not torch.equal(init["net.0.weight"], w0["net.0.weight"])
    # ... rank 1 started from a different init, so agreement means weights were broadcast and synced
    first, last, steps = (tmp_path / "rank0.loss").read_text().split()
    assert float(last) < float(first)
    # 256 samples / global batch 32 = 8 steps per epoch, whatever the number of processes
    assert int(steps) == 16
    assert (tmp_path / "rank1.loss").read_text() == (tmp_path / "rank0.loss").read_text()
    # only rank 0 wrote the checkpoint and log
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == [
        "log.jsonl",
        "train_state.json",
        "train_state.safetensors",
    ]
