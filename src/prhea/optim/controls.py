"""How a searched parameter vector becomes an H-step action sequence.

- Per-step actions (the paper's, `knots=None`): the vector is the H x action_dim sequence.
- K knots per sequence: the vector is K x action_dim knot values, and the actions between
  them are interpolated, zero-order (knot k holds for steps floor(k H / K) to
  floor((k + 1) H / K) - 1), linear, or cubic (Hermite, with finite-difference slopes, as
  MuJoCo MPC's splines; knots at t_k = k (H - 1) / (K - 1)), then clipped to the bounds.
Every interpolation is linear in the knots: actions = W knots, W (H x K), which makes the
least-squares fit to given actions (`fit`) and the shift by executed steps (`shift`) two
small matrix products.
"""

from __future__ import annotations

import numpy as np

INTERPOLATIONS = ("zero", "linear", "cubic")


def _weights(interpolation: str, knots: int, horizon: int, times: np.ndarray) -> np.ndarray:
    """W (len(times), K): the interpolated value at each time, per knot; 0 past the end."""
    w = np.zeros((times.size, knots))
    inside = (times >= 0) & (times <= horizon - 1 + 1e-9)
    t = np.where(inside, times, 0.0)
    rows = np.flatnonzero(inside)
    if interpolation == "zero":
        w[rows, np.minimum(np.floor(t[rows] * knots / horizon + 1e-9).astype(int), knots - 1)] = 1
        return w
    spacing = (horizon - 1) / (knots - 1)
    j = np.minimum(np.floor(t[rows] / spacing + 1e-9).astype(int), knots - 2)
    u = t[rows] / spacing - j
    if interpolation == "linear":
        w[rows, j] += 1 - u
        w[rows, j + 1] += u
        return w
    # cubic Hermite: p(u) = h00 p_j + h10 m_j + h01 p_j+1 + h11 m_j+1, slopes per knot spacing
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    slopes = np.zeros((knots, knots))  # slope of knot k (per spacing) in terms of the knots
    for k in range(knots):
        lo, hi = max(k - 1, 0), min(k + 1, knots - 1)
        slopes[k, hi] += 1 / (hi - lo)
        slopes[k, lo] -= 1 / (hi - lo)
    w[rows, j] += h00
    w[rows, j + 1] += h01
    w[rows] += h10[:, None] * slopes[j] + h11[:, None] * slopes[j + 1]
    return w


class Controls:
    """The map from a searched vector (D = K x action_dim, time-major) to actions."""

    def __init__(
        self,
        horizon: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        knots: int | None = None,
        interpolation: str = "zero",
    ) -> None:
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}")
        self.horizon = horizon
        self.per_step = knots is None
        self.knots = horizon if knots is None else knots
        if not 1 <= self.knots <= horizon:
            raise ValueError(f"knots must be between 1 and the horizon {horizon}")
        if interpolation != "zero" and self.knots < 2:
            raise ValueError(f"{interpolation} interpolation needs at least 2 knots")
        self.interpolation = interpolation
        self.action_low, self.action_high = action_low, action_high
        self.action_dim = action_low.size
        self.center = (action_low + action_high) / 2
        self.low = np.tile(action_low, self.knots)
        self.high = np.tile(action_high, self.knots)
        self.dim = self.knots * self.action_dim
        if interpolation == "zero":
            self.knot_times = np.ceil(np.arange(self.knots) * horizon / self.knots - 1e-9)
        else:
            self.knot_times = np.arange(self.knots) * (horizon - 1) / (self.knots - 1)
        # W (H x K); per step it would be an H x H identity, which is never built
        self.basis = (
            None
            if self.per_step
            else _weights(interpolation, self.knots, horizon, np.arange(horizon, dtype=float))
        )

    def actions(self, params: np.ndarray) -> np.ndarray:
        """(N, H, action_dim) actions of (N, D) vectors, within the bounds."""
        n = len(params)
        if self.per_step:
            return params.reshape(n, self.horizon, self.action_dim)
        knots = params.reshape(n, self.knots, self.action_dim)
        actions = np.einsum("hk,nka->nha", self.basis, knots)
        return np.clip(actions, self.action_low, self.action_high)

    def fit(self, actions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """The (N, D) vectors whose actions are closest to `actions` (N, H, action_dim) over
        each sequence's first `lengths[i]` steps, in least squares (per step: the actions
        themselves); the minimum-norm deviation from the middle of the box where the steps
        do not determine every knot; clipped to the bounds."""
        n = len(actions)
        if self.per_step:
            return actions.reshape(n, -1)
        out = np.empty((n, self.knots, self.action_dim))
        for i in range(n):
            steps = max(1, int(lengths[i]))
            solution, *_ = np.linalg.lstsq(
                self.basis[:steps], actions[i, :steps] - self.center, rcond=None
            )
            out[i] = solution + self.center
        return np.clip(out.reshape(n, -1), self.low, self.high)

    def shift(self, params: np.ndarray, steps: int) -> np.ndarray:
        """Vectors (..., D) of the sequences that start `steps` env steps later: each knot
        takes the old sequence's value at its time + `steps`, and times past the horizon the
        middle of the action box (per step: the paper's shift of the previous best)."""
        shape = params.shape
        rows = params.reshape(-1, self.knots, self.action_dim)
        if self.per_step:
            shifted = np.tile(self.center, (len(rows), self.horizon, 1))
            keep = max(0, self.horizon - steps)
            shifted[:, :keep] = rows[:, steps:]
            return shifted.reshape(shape)
        times = self.knot_times + steps
        moved = np.einsum(
            "jk,nka->nja", _weights(self.interpolation, self.knots, self.horizon, times), rows
        )
        past = times > self.horizon - 1 + 1e-9
        moved[:, past] = self.center
        return np.clip(moved.reshape(shape), self.low, self.high)
