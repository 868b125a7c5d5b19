"""A toy trainable module and a synthetic window dataset for the training-loop tests.

The toy has dropout (exercises the RNG state), BatchNorm (exercises buffers) and a frozen layer
(exercises the trainable-parameter filter), and follows the vertiplan ``loss(batch)`` contract.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.data import Dataset


class SyntheticWindows(Dataset):
    """``n`` deterministic samples: "deltas" (20, 6), "actions" (20, 2) and a target that is a fixed
    nonlinear function of the last delta and action (so a small MLP can learn it)."""

    def __init__(self, n: int = 256, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.deltas = torch.randn(n, 20, 6, generator=g) * 0.1
        self.actions = torch.rand(n, 20, 2, generator=g) * 2 - 1
        last = torch.cat([self.deltas[:, -1], self.actions[:, -1]], dim=-1)
        w = torch.randn(8, 6, generator=torch.Generator().manual_seed(123))
        self.target = torch.tanh(last @ w) * 0.5

    def __len__(self) -> int:
        return self.deltas.shape[0]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"deltas": self.deltas[i], "actions": self.actions[i], "target_delta": self.target[i]}


class ToyModel(nn.Module):
    def __init__(self, hidden: int = 32) -> None:
        super().__init__()
        self.frozen = nn.Linear(8, 8)
        self.frozen.requires_grad_(False)
        self.net = nn.Sequential(
            nn.Linear(8 + 8, hidden),
            nn.BatchNorm1d(hidden),
            nn.GELU(),
            nn.Dropout(0.2),
            nn.Linear(hidden, 6),
        )

    def forward(self, deltas: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = torch.cat([deltas[:, -1], actions[:, -1]], dim=-1)
        return self.net(torch.cat([x, self.frozen(x)], dim=-1))

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        pred = self(batch["deltas"], batch["actions"])
        loss = torch.mean((pred.float() - batch["target_delta"]) ** 2)
        return loss, {"mse": float(loss.detach())}


class SyntheticFullWindows(Dataset):
    """``n`` deterministic samples with every WindowDataset key (shapes as in CONTRACT.md); the
    target delta depends on the action and on the patch, so models have something to learn."""

    def __init__(self, n: int = 96, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        # one terrain sequence; window i sees steps i..i+19 and next step i+20, like consecutive
        # windows of an episode (so they share 19 patches)
        seq = torch.randn(n + 20, 1, 1, generator=g) * 0.3
        ramp = torch.linspace(-1, 1, 40)
        self.seq = (seq * ramp[None, :, None]).clamp(-1, 1).expand(n + 20, 40, 40).contiguous()
        base = seq[torch.arange(n)[:, None] + torch.arange(21)[None]]  # (n, 21, 1, 1)
        self.actions = torch.rand(n, 20, 2, generator=g) * 2 - 1
        self.deltas = torch.randn(n, 20, 6, generator=g) * 0.02
        self.poses = torch.cumsum(self.deltas, 1)
        slope = base[:, 19, 0, 0]
        self.target_delta = torch.stack(
            [
                0.1 * self.actions[:, -1, 0],
                0.01 * self.actions[:, -1, 1],
                0.05 * slope,
                0.0 * slope,
                0.1 * slope,
                0.05 * self.actions[:, -1, 1],
            ],
            -1,
        )
        self.goal = torch.randn(n, 2, generator=g)

    def __len__(self) -> int:
        return self.actions.shape[0]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {
            "patches": self.seq[i : i + 20],
            "next_patch": self.seq[i + 20],
            "poses": self.poses[i],
            "deltas": self.deltas[i],
            "actions": self.actions[i],
            "target_delta": self.target_delta[i],
            "next_pose": self.poses[i, -1] + self.target_delta[i],
            "goal": self.goal[i],
            "target_action": self.actions[i, -1],
        }
