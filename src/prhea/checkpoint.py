"""The on-disk checkpoint: one `.npz` of named arrays with a JSON header, no pickle.

`docs/checkpoint-format.md` documents every array. A file holds:
- `header`: UTF-8 JSON as a uint8 array: format name and version, kind ("training" or
  "weights"), env id, observation and action sizes, the config, library versions, counters,
  RNG states, and the name, shape and dtype of every other array;
- `params/...`: the network weights (float32);
- for kind "training" also `opt/NNN` (optimiser state leaves), `buffer/...` (replay buffer),
  `planner/...` (warm start) and `env/...` (the training env's state mid-episode).

Files are written atomically (temporary file, fsync, rename) and read with
`allow_pickle=False`. Any defect gives a `CheckpointError` with a one-line message.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from prhea.files import atomic_write_bytes
from prhea.mlp import param_shapes  # numpy only: reading a checkpoint needs no JAX

FORMAT = "prhea-checkpoint"
VERSION = 1
FILENAME = "checkpoint.npz"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, truncated, corrupt, or for another task."""


def versions() -> dict[str, str]:
    import gymnasium
    import jax
    import mujoco
    import optax

    import prhea

    return {
        "prhea": prhea.__version__,
        "mujoco": mujoco.__version__,
        "gymnasium": gymnasium.__version__,
        "jax": jax.__version__,
        "optax": optax.__version__,
        "numpy": np.__version__,
    }


def numerics() -> dict[str, Any]:
    """What sets the last bits of prhea's arithmetic on this machine besides the library
    versions: the CPU architecture, the kernels each BLAS picked for this CPU (OpenBLAS
    chooses per CPU: AVX-512 and AVX2 kernels round differently) and NumPy's SIMD targets.
    A run repeats bit for bit only where these match too."""
    import platform

    from threadpoolctl import threadpool_info

    blas = sorted(
        {
            f"{info.get('internal_api')} {info.get('architecture')}"
            for info in threadpool_info()
            if info.get("user_api") == "blas"
        }
    )
    umath = getattr(getattr(np, "_core", None), "_multiarray_umath", None)
    features = getattr(umath, "__cpu_features__", {})
    simd = [t for t in getattr(umath, "__cpu_dispatch__", ()) if features.get(t)]
    return {"machine": platform.machine(), "blas": blas, "numpy_simd": simd}


def numerics_differ(
    saved_on: dict[str, Any] | None, here: dict[str, Any] | None = None
) -> str | None:
    """How `numerics()` of the machine a checkpoint was written on (`saved_on`) differs from
    this machine's (`here`, default `numerics()`), e.g. "blas openblas Haswell there,
    openblas SkylakeX here"; None where they match or the checkpoint did not record them."""
    if saved_on is None:
        return None
    here = numerics() if here is None else here

    def shown(value: Any) -> str:
        return " ".join(map(str, value)) if isinstance(value, list) else str(value)

    differs = [
        f"{key} {shown(saved_on.get(key))} there, {shown(here[key])} here"
        for key in here
        if saved_on.get(key) != here[key]
    ]
    return "; ".join(differs) or None


def save(path: Path, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` and `header` (plus format, versions and array shapes) atomically."""
    arrays = {name: np.asarray(value) for name, value in arrays.items()}
    for name, value in arrays.items():
        if value.dtype == object:
            raise TypeError(f"array {name!r} has dtype object, which would need pickle")
    full = {
        "format": FORMAT,
        "version": VERSION,
        "versions": versions(),
        "numerics": numerics(),
        **header,
        "arrays": {n: {"shape": list(a.shape), "dtype": str(a.dtype)} for n, a in arrays.items()},
    }
    payload = np.frombuffer(json.dumps(full, sort_keys=True).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, header=payload, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def read_header(path: Path) -> dict[str, Any]:
    """Only the header of a checkpoint file, unchecked (`load` checks the whole file): what
    a command reads before deciding how to load it, without reading every array twice."""
    try:
        with np.load(path, allow_pickle=False) as f:
            header = json.loads(f["header"].tobytes().decode())
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise CheckpointError(f"{path} has no readable header ({exc})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path} has a corrupt header (not a table)")
    return header


def load(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a checkpoint file or a run directory's; check it against its own header."""
    path = Path(path)
    if path.is_dir():
        path = path / FILENAME
    if not path.exists():
        hint = ""
        if (path.parent / "train" / FILENAME).exists():  # a grid job's folder
            hint = f"; its training run is {path.parent / 'train'}"
        raise CheckpointError(f"no checkpoint at {path}{hint}")
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as exc:
        raise CheckpointError(f"cannot read {path} ({exc.strerror})") from None
    if magic != b"PK\x03\x04" and not magic.startswith(b"\x80"):  # neither .npz nor pickle
        what = "empty" if not magic else "not an .npz archive"
        raise CheckpointError(f"{path} is {what}: not a prhea checkpoint")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {name: f[name] for name in f.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        if "allow_pickle" in str(exc):
            raise CheckpointError(
                f"{path} holds pickled objects, which prhea never loads: not a prhea checkpoint"
            ) from None
        raise CheckpointError(f"{path} is truncated or corrupt ({exc})") from None
    if "header" not in arrays:
        raise CheckpointError(f"{path} has no header: not a prhea checkpoint")
    try:
        header = json.loads(arrays.pop("header").tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path} has a corrupt header ({exc})") from None
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise CheckpointError(
            f"{path} is not a {FORMAT} version {VERSION} file "
            f"(format {header.get('format')!r}, version {header.get('version')!r})"
        )
    declared = header.get("arrays", {})
    if set(declared) != set(arrays):
        missing = sorted(set(declared) ^ set(arrays))
        raise CheckpointError(f"{path} does not hold the arrays its header lists: {missing}")
    for name, spec in declared.items():
        if list(arrays[name].shape) != spec["shape"] or str(arrays[name].dtype) != spec["dtype"]:
            raise CheckpointError(f"{path}: array {name!r} does not match its header")
    return header, arrays


def check_task(header: dict[str, Any], env_id: str, obs_dim: int, action_dim: int) -> None:
    """Reject a checkpoint made for another task or with other network sizes."""
    _check_env_id(header, env_id)
    if (header.get("obs_dim"), header.get("action_dim")) != (obs_dim, action_dim):
        kwargs = trained_env_kwargs(header)
        options = " ".join(env_kwargs_options(kwargs))
        made_with = f"; it was made with --env-kwargs {options}" if kwargs else ""
        raise CheckpointError(
            f"checkpoint has obs/action sizes {header.get('obs_dim')}/{header.get('action_dim')}"
            f", {env_id} has {obs_dim}/{action_dim}{made_with}"
        )


def _check_env_id(header: dict[str, Any], env_id: str) -> None:
    if header.get("env_id") != env_id:
        raise CheckpointError(f"checkpoint is for {header.get('env_id')!r}, not {env_id!r}")


def env_kwargs_options(kwargs: dict[str, Any]) -> list[str]:
    """`gymnasium.make` keyword arguments as `--env-kwargs` takes them (KEY:VALUE)."""
    return [f"{key}:{value!r}" for key, value in kwargs.items()]


def trained_env_kwargs(header: dict[str, Any]) -> dict[str, Any]:
    """The `gymnasium.make` keyword arguments a checkpoint's networks were trained with
    (render_mode, which older runs may record, is left out: the player sets it)."""
    if "env_kwargs" in header:  # weights
        kwargs = dict(header["env_kwargs"])
    else:
        kwargs = dict(header.get("config", {}).get("env_kwargs", {}))
    kwargs.pop("render_mode", None)
    return kwargs


def params_from(arrays: dict[str, np.ndarray], obs_dim: int, action_dim: int) -> dict:
    """The `params/...` arrays as a parameter dict, checked against the network shapes."""
    params = {}
    for name, shape in param_shapes(obs_dim, action_dim).items():
        key = f"params/{name}"
        if key not in arrays:
            raise CheckpointError(f"checkpoint lacks {key}")
        if arrays[key].shape != shape:
            raise CheckpointError(f"{key} has shape {arrays[key].shape}, expected {shape}")
        if not np.all(np.isfinite(arrays[key])):
            raise CheckpointError(
                f"{key} holds NaN or infinite weights: the networks had diverged when this "
                "checkpoint was written"
            )
        params[name] = arrays[key].astype(np.float32)
    return params


def save_weights(
    path: Path,
    env_id: str,
    obs_dim: int,
    action_dim: int,
    params: dict,
    note: str = "",
    env_kwargs: dict[str, Any] | None = None,
) -> None:
    """A weights-only checkpoint (kind "weights"): what `prhea play --algo prhea` needs.
    `env_kwargs`: the `gymnasium.make` keyword arguments it was trained with, if any."""
    save(
        path,
        {
            "kind": "weights",
            "env_id": env_id,
            "obs_dim": obs_dim,
            "action_dim": action_dim,
            "note": note,
            **({"env_kwargs": dict(env_kwargs)} if env_kwargs else {}),
        },
        {f"params/{k}": np.asarray(v, dtype=np.float32) for k, v in params.items()},
    )


PRETRAINED = "pretrained"


PRETRAINED_DIR = Path(__file__).parent / "pretrained"


def pretrained_tasks() -> list[str]:
    """The task ids that a prior ships for, sorted."""
    return sorted(p.stem for p in PRETRAINED_DIR.glob("*.npz"))


def pretrained_path(env_id: str) -> Path:
    """The weights shipped in the package for `env_id` (`--checkpoint pretrained`)."""
    path = PRETRAINED_DIR / f"{env_id}.npz"
    if not path.exists():
        shipped = ", ".join(pretrained_tasks()) or "none"
        raise CheckpointError(f"no pretrained prior for {env_id}; shipped: {shipped}")
    return path


def load_params(path: Path | str, env_id: str, obs_dim: int, action_dim: int) -> dict:
    """Network weights from any prhea checkpoint (training or weights) for `env_id`;
    `path` "pretrained" means the weights shipped with prhea."""
    header, arrays = load_for(path, env_id)
    check_task(header, env_id, obs_dim, action_dim)
    return params_from(arrays, obs_dim, action_dim)


def load_for(path: Path | str, env_id: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A checkpoint of `env_id` (`path` as `load_params` takes it): its header and arrays,
    before the env is made (its network sizes are checked by `check_task` then)."""
    if str(path) == PRETRAINED:
        path = pretrained_path(env_id)
    header, arrays = load(path)
    _check_env_id(header, env_id)
    return header, arrays


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """A generator's state as JSON (PCG64's 128-bit integers as decimal strings)."""
    state = rng.bit_generator.state
    return {
        "bit_generator": state["bit_generator"],
        "state": {k: str(v) for k, v in state["state"].items()},
        "has_uint32": state["has_uint32"],
        "uinteger": state["uinteger"],
    }


def restore_rng(saved: dict[str, Any]) -> np.random.Generator:
    if saved.get("bit_generator") != "PCG64":
        raise CheckpointError(f"unsupported generator {saved.get('bit_generator')!r}")
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = {
        "bit_generator": "PCG64",
        "state": {k: int(v) for k, v in saved["state"].items()},
        "has_uint32": saved["has_uint32"],
        "uinteger": saved["uinteger"],
    }
    return rng
