"""Replay buffer of (state, action, R_t) triples (Algorithm 1, lines 23-24; Table IV)."""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    """A ring buffer of the last `capacity` samples, sampled uniformly.

    The arrays and the two counters are the buffer's whole state (see `state` / `load`).
    """

    def __init__(self, capacity: int, obs_dim: int, action_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, action_dim), dtype=np.float32)
        self.returns = np.zeros(capacity, dtype=np.float32)
        self.size = 0
        self.cursor = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray) -> None:
        """Append T samples: obs (T, obs_dim), actions (T, A), returns (T,)."""
        for o, a, r in zip(obs, actions, returns, strict=True):
            self.obs[self.cursor] = o
            self.actions[self.cursor] = a
            self.returns[self.cursor] = r
            self.cursor = (self.cursor + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def sample(
        self, rng: np.random.Generator, batches: int, batch_size: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`batches` uniform minibatches: (batches, batch_size, ...) arrays."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer")
        idx = rng.integers(0, self.size, size=(batches, batch_size))
        return self.obs[idx], self.actions[idx], self.returns[idx]

    def state(self) -> dict[str, np.ndarray]:
        return {
            "buffer/obs": self.obs,
            "buffer/actions": self.actions,
            "buffer/returns": self.returns,
            "buffer/size": np.array(self.size, dtype=np.int64),
            "buffer/cursor": np.array(self.cursor, dtype=np.int64),
        }

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        for name in ("obs", "actions", "returns"):
            target = getattr(self, name)
            source = arrays[f"buffer/{name}"]
            if source.shape != target.shape:
                raise ValueError(f"buffer/{name} has shape {source.shape}, expected {target.shape}")
            target[...] = source
        self.size = int(arrays["buffer/size"])
        self.cursor = int(arrays["buffer/cursor"])
