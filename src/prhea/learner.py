"""The NT minibatch updates of a training cycle (Algorithm 1, line 25), natively or in JAX.

Both learners hold the same state, the network parameters and RMSProp's mean squares as
float32 arrays keyed by name, and compute the same updates (`nets.train_steps`: equation 5,
global-norm clipping, RMSProp), so a checkpoint does not depend on the learner.

- `NativeLearner` (the default where the kernel is built): the C step in `prhea/_learn.c`,
  the policy's gradient on one thread and the value's on another, float32. It removes the
  dispatch cost of XLA's small ops, which is most of a cycle's learning time (measured in
  docs/benchmarks.md).
- `JaxLearner`: `nets.train_steps`, one jitted `lax.scan`; the reference the native learner
  is tested against, and the fallback.
"""

from __future__ import annotations

import ctypes
import weakref

import numpy as np

from prhea import kernel
from prhea.config import LEARNERS, LearnConfig, LearnerUnavailableError
from prhea.mlp import HIDDEN, LEAK, Params

# This module imports JAX only for a `JaxLearner` (`prhea.nets`), so that commands which
# never learn start without it.

NETWORKS = ("policy", "value")
# Each network's parameters in the native layout (see _learn.c); log_std only in the policy.
LAYOUT = ("w1", "b1", "w2", "b2", "w3", "b3", "log_std")


class Learner:
    """Network parameters and optimiser state; `update` runs one cycle's NT updates."""

    def __init__(self, params: Params, config: LearnConfig) -> None:
        self.config = config
        self.names = sorted(params)  # optax's leaf order, which checkpoints use

    @property
    def params(self) -> dict[str, np.ndarray]:
        """The current parameters (float32 arrays by name; read them, do not keep them)."""
        raise NotImplementedError

    def mean_squares(self) -> list[np.ndarray]:
        """RMSProp's running mean squares, one per parameter in sorted-name order."""
        raise NotImplementedError

    def load(self, params: Params, mean_squares: list[np.ndarray]) -> None:
        """Continue from saved parameters and mean squares (as `mean_squares()` gives)."""
        raise NotImplementedError

    def update(
        self, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray
    ) -> tuple[float, float]:
        """NT updates on minibatches obs (NT, B, obs_dim), actions (NT, B, A), returns
        (NT, B); returns the policy and value losses, each averaged over the NT updates."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop the learner's threads, if any."""


class JaxLearner(Learner):
    """`nets.train_steps`: the NT updates as one jitted `lax.scan`."""

    def __init__(self, params: Params, config: LearnConfig) -> None:
        from prhea.nets import make_optimizer

        super().__init__(params, config)
        self.optimizer = make_optimizer(config)
        self._params = _on_jax(params)
        self._state = self.optimizer.init(self._params)

    @property
    def params(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self._params.items()}

    def mean_squares(self) -> list[np.ndarray]:
        import jax

        return [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(self._state)]

    def load(self, params: Params, mean_squares: list[np.ndarray]) -> None:
        import jax
        import jax.numpy as jnp

        self._params = _on_jax(params)
        treedef = jax.tree_util.tree_structure(self.optimizer.init(self._params))
        self._state = jax.tree_util.tree_unflatten(
            treedef, [jnp.asarray(v, jnp.float32) for v in mean_squares]
        )

    def update(
        self, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray
    ) -> tuple[float, float]:
        from prhea.nets import train_steps

        self._params, self._state, losses = train_steps(
            self.optimizer, self._params, self._state, obs, actions, returns
        )
        return float(losses["policy_loss"]), float(losses["value_loss"])


def _on_jax(arrays: dict) -> dict:
    """The arrays as JAX float32 arrays, under the same keys."""
    import jax.numpy as jnp

    return {k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()}


class LearnJob(ctypes.Structure):
    """Mirror of `prhea_learn_job` in `_learn.c`."""

    _fields_ = [
        ("updates", ctypes.c_int32),
        ("batch", ctypes.c_int32),
        ("obs_dim", ctypes.c_int32),
        ("action_dim", ctypes.c_int32),
        ("hidden", ctypes.c_int32),
        ("leak", ctypes.c_float),
        ("learning_rate", ctypes.c_float),
        ("decay", ctypes.c_float),
        ("one_minus_decay", ctypes.c_float),
        ("eps", ctypes.c_float),
        ("max_norm", ctypes.c_float),
        ("obs", ctypes.c_void_p),
        ("actions", ctypes.c_void_p),
        ("returns", ctypes.c_void_p),
        ("params", ctypes.c_void_p * 2),
        ("nu", ctypes.c_void_p * 2),
        ("grad", ctypes.c_void_p * 2),
        ("scratch", ctypes.c_void_p * 2),
        ("losses", ctypes.c_void_p),
        ("square_sum", (ctypes.c_double * 2) * 2),
        ("nthread", ctypes.c_int32),
        ("arrived", ctypes.c_int32),
        ("phase", ctypes.c_int32),
    ]


class NativeLearner(Learner):
    """The C learning step (`prhea/_learn.c`) on a pool of up to two threads.

    Each network's parameters and mean squares live in one flat float32 array that the kernel
    updates in place; `params` are views of them. With `pool` (a pool of the same library,
    e.g. the forward model's, `NativeModel.pool`), the updates run on up to two of its
    threads, and the pool stays its owner's; without, the learner makes its own of `threads`.
    """

    def __init__(
        self,
        params: Params,
        config: LearnConfig,
        library: kernel.Library,
        threads: int = 2,
        pool: int | None = None,
    ) -> None:
        super().__init__(params, config)
        library.check_struct("prhea_learn_job_size", LearnJob)
        self._learn = library.function(
            "prhea_learn", [ctypes.c_void_p, ctypes.c_void_p], ctypes.c_int32
        )
        self.obs_dim, self.action_dim = params["policy/w1"].shape[0], params["policy/b3"].shape[0]
        if params["policy/w2"].shape != (HIDDEN, HIDDEN):
            raise ValueError(f"the native learner needs {HIDDEN}-unit hidden layers")
        shapes = {k: np.shape(v) for k, v in params.items()}
        self._flat, self._views = {}, {}
        for kind in ("params", "nu"):
            for net in NETWORKS:
                names = [f"{net}/{leaf}" for leaf in LAYOUT if f"{net}/{leaf}" in shapes]
                flat = np.zeros(sum(int(np.prod(shapes[n])) for n in names), dtype=np.float32)
                self._flat[kind, net] = flat
                offset = 0
                for name in names:
                    size = int(np.prod(shapes[name]))
                    self._views[kind, name] = flat[offset : offset + size].reshape(shapes[name])
                    offset += size
        self._grad = {net: np.zeros_like(self._flat["params", net]) for net in NETWORKS}
        self._scratch: dict[str, np.ndarray] = {}
        self._losses = np.zeros((0, 2), dtype=np.float32)
        self.load(params, [np.ones(shapes[n], np.float32) for n in self.names])  # optax init
        if pool is None:
            pool = library.pool_create(max(1, min(2, threads)))
            if not pool:
                raise RuntimeError("the native kernel could not allocate its thread pool")
            self._finalizer = weakref.finalize(self, library.pool_destroy, pool)
        else:  # borrowed: its owner destroys it
            self._finalizer = weakref.finalize(self, lambda: None)
        self._pool = pool
        c = config
        self._job = LearnJob(
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            hidden=HIDDEN,
            leak=LEAK,
            learning_rate=c.learning_rate,
            decay=c.rms_decay,
            one_minus_decay=1.0 - c.rms_decay,
            eps=c.rms_eps,
            max_norm=c.max_grad_norm,
        )
        for i, net in enumerate(NETWORKS):
            self._job.params[i] = self._flat["params", net].ctypes.data
            self._job.nu[i] = self._flat["nu", net].ctypes.data
            self._job.grad[i] = self._grad[net].ctypes.data

    @property
    def params(self) -> dict[str, np.ndarray]:
        return {name: self._views["params", name] for name in self.names}

    def mean_squares(self) -> list[np.ndarray]:
        return [self._views["nu", name].copy() for name in self.names]

    def load(self, params: Params, mean_squares: list[np.ndarray]) -> None:
        if sorted(params) != self.names or len(mean_squares) != len(self.names):
            raise ValueError("parameters or mean squares do not match the networks")
        for name, nu in zip(self.names, mean_squares, strict=True):
            self._views["params", name][...] = np.asarray(params[name], dtype=np.float32)
            self._views["nu", name][...] = np.asarray(nu, dtype=np.float32)

    def _scratch_for(self, batch: int) -> None:
        """Scratch arrays sized for minibatches of `batch` (see `prhea_learn_job`)."""
        if self._scratch and self._scratch["policy"].size >= self._scratch_size(batch, "policy"):
            return
        for i, net in enumerate(NETWORKS):
            self._scratch[net] = np.zeros(self._scratch_size(batch, net), dtype=np.float32)
            self._job.scratch[i] = self._scratch[net].ctypes.data

    def _scratch_size(self, batch: int, net: str) -> int:
        out = self.action_dim if net == "policy" else 1
        return 5 * batch * HIDDEN + 2 * batch * out + HIDDEN * max(HIDDEN, out)

    def update(
        self, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray
    ) -> tuple[float, float]:
        if self._pool is None:
            raise RuntimeError("this learner was closed")
        obs = np.ascontiguousarray(obs, dtype=np.float32)
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        returns = np.ascontiguousarray(returns, dtype=np.float32)
        updates, batch = returns.shape
        if obs.shape != (updates, batch, self.obs_dim) or actions.shape != (
            updates,
            batch,
            self.action_dim,
        ):
            raise ValueError("minibatch shapes do not match the networks")
        self._scratch_for(batch)
        if len(self._losses) < updates:
            self._losses = np.zeros((updates, 2), dtype=np.float32)
        job = self._job
        job.updates, job.batch = updates, batch
        job.obs, job.actions = obs.ctypes.data, actions.ctypes.data
        job.returns = returns.ctypes.data
        job.losses = self._losses.ctypes.data
        self._learn(self._pool, ctypes.addressof(job))
        policy_loss, value_loss = self._losses[:updates].mean(axis=0, dtype=np.float64)
        return float(policy_loss), float(value_loss)

    def close(self) -> None:
        self._finalizer()
        self._pool = None


def native_available() -> bool:
    """Whether the native learning step is built (and not disabled by `PRHEA_NO_NATIVE`)."""
    return kernel.load() is not None


def make_learner(
    params: Params,
    config: LearnConfig,
    backend: str = "auto",
    threads: int = 2,
    pool: int | None = None,
) -> Learner:
    """The native learner where the kernel is built (or `backend="native"`), else JAX.
    A native learner runs on `pool` where one is given (see `NativeLearner`)."""
    if backend not in LEARNERS:
        raise ValueError(f"unknown learner {backend!r}; choose from {', '.join(LEARNERS)}")
    if backend in ("auto", "native") and native_available():
        return NativeLearner(params, config, kernel.load(), threads, pool)
    if backend == "native":
        why = (
            f"is disabled by {kernel.DISABLE_VARIABLE}"
            if kernel.disabled()
            else "is not built (reinstall prhea with a C compiler)"
        )
        raise LearnerUnavailableError(
            f"the native learner {why}; use the jax learner (--learner jax)"
        )
    return JaxLearner(params, config)
