"""Run directories: checkpoints that survive crashes, and loading trained agents back.

A run directory holds::

    config.yaml          the resolved configuration
    metrics.csv          one row per chunk of updates
    checkpoints/         ckpt-<chunk>.jfc (the last K) and best.jfc (the chunk with the best
                         validation score, select_by; training success with validation_scenarios=0)
    episodes.npz         per update and seed: training episodes ended and their return sum
    learning_curve.png   return and success rate against environment steps
    summary.json         totals and the final evaluation of best.jfc on the development set
    events.*             TensorBoard scalars (when tensorboardX is installed)

**Checkpoint format** (``.jfc``): a magic line, a JSON header (format
version, metadata, the versions and platform that wrote it, the SHA-256 of
the payload, the shape and dtype of every array), then the payload: the runner state's leaves as msgpack (flax
serialization).  PRNG keys are stored as their raw key data and re-wrapped.  A large array that one
value mostly fills (the empty regions of a replay's observations) is stored losslessly as that
value's bits, a bit mask of where it stands and the other elements (format 2); the bits read back
are the bits written.
Files are written to a temporary name, flushed, fsynced and renamed, so a
checkpoint is either complete or absent; a truncated or altered file fails
its checksum and raises :class:`CheckpointError` naming the file, as does a
file of a newer format version than this jaxfrenet reads.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from jax.experimental import multihost_utils

import jaxfrenet
from jaxfrenet import config as C
from jaxfrenet.agents import baselines, ddpg
from jaxfrenet.agents.frame_replay import FrameReplay
from jaxfrenet.agents.replay import ReplayBuffer
from jaxfrenet.env.highway import env_slice

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "list_checkpoints", "latest_checkpoint",
           "best_checkpoint", "chosen_checkpoint", "atomic_write", "load_agent", "policy_state", "read_arrays",
           "software", "cpu_model", "cpu_id"]

MAGIC = b"JAXFRENET-CHECKPOINT\n"
VERSION = 2
# Arrays of at least this many bytes, in which one bit pattern fills at least this share of a
# sample, are stored as that pattern, a packed mask and the other elements.
_FILL_MIN_BYTES = 1 << 20
_FILL_MIN_SHARE = 0.25
_FILL_SAMPLE = 1 << 16


def software() -> dict:
    """The versions and platform a run depends on to be bit-identical (recorded in checkpoints)."""
    return {"jaxfrenet": jaxfrenet.__version__, "jax": jax.__version__, "jaxlib": importlib.metadata.version("jaxlib"),
            "numpy": np.__version__, "python": platform.python_version(), "backend": jax.default_backend(),
            "machine": platform.machine(), "cpu": platform.processor() or cpu_model(), "cpu_id": cpu_id()}


def _cpuinfo(text: str | None = None) -> dict[str, str]:
    """The first processor's ``key: value`` lines of ``/proc/cpuinfo`` (or of ``text``); {} where there is none."""
    if text is None:
        try:
            with open("/proc/cpuinfo") as f:
                text = f.read()
        except OSError:
            return {}
    info = {}
    for line in text.splitlines():
        if not line.strip():
            if info:
                break
            continue
        key, _, value = line.partition(":")
        info.setdefault(key.strip(), value.strip())
    return info


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo``; empty where there is none."""
    return _cpuinfo().get("model name", "")


def cpu_id(cpuinfo: str | None = None) -> str:
    """The CPU as XLA's code generation sees it: ``"<vendor> family <f> model <m>, <isa>"`` on x86.

    XLA-CPU compiles for the host's instruction set, so two CPUs that report one model name but
    differ in generation or vector width can sum in another order and learn other figures from
    the same seed.  ``cpuinfo`` is the text of ``/proc/cpuinfo`` (read when None);
    the result is empty where there is none (not Linux).
    """
    info = _cpuinfo(cpuinfo)
    if "vendor_id" in info:                             # x86
        flags = set(info.get("flags", "").split())
        isa = next((name for name, flag in (("avx512", "avx512f"), ("avx2", "avx2"), ("avx", "avx"))
                    if flag in flags), "sse")
        return f"{info['vendor_id']} family {info.get('cpu family', '?')} model {info.get('model', '?')}, {isa}"
    if "CPU implementer" in info:                       # Arm
        isa = "sve" if "sve" in info.get("Features", "").split() else "neon"
        return f"Arm implementer {info['CPU implementer']} part {info.get('CPU part', '?')}, {isa}"
    return ""


def software_comment() -> str:
    """``software()`` as a YAML comment line, for the top of config.yaml."""
    return "# written by " + ", ".join(f"{k} {v}" for k, v in software().items()) + "\n"


def software_differences(recorded: dict | None) -> list[str]:
    """``key: recorded -> now`` for each recorded version or platform field that differs from this process."""
    now = software()
    return [f"{k}: {recorded[k]} -> {now[k]}" for k in now if recorded and k in recorded and recorded[k] != now[k]]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, corrupt, or from another configuration."""


def atomic_write(path, data: bytes | str):
    """Writes ``data`` to ``path`` via a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A unique temporary name: two writers of one file each rename a complete file of their own.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def save_checkpoint(path, state, meta: dict) -> Path:
    """Writes ``state`` (any pytree of arrays) and JSON-able ``meta`` to ``path`` atomically."""
    leaves = jax.tree.leaves(state)
    if any(getattr(x, "is_fully_addressable", True) is False for x in leaves):
        # Multi-host: every process gathers, process 0 writes.
        leaves = [multihost_utils.process_allgather(x, tiled=True) if not _is_key(x) else x for x in leaves]
    if jax.process_index() != 0:
        return Path(path)
    arrays, keys = [], []
    for x in leaves:
        if _is_key(x):
            keys.append(str(jax.random.key_impl(x)))
            arrays.append(np.asarray(jax.random.key_data(x)))
        else:
            keys.append(None)
            arrays.append(np.asarray(x))
    stored, fills = zip(*[_encode(a) for a in arrays]) if arrays else ((), ())
    payload = serialization.msgpack_serialize({str(i): a for i, a in enumerate(stored)})
    header = {
        "version": VERSION, "meta": meta, "written_by": software(), "sha256": hashlib.sha256(payload).hexdigest(),
        "leaves": [{"shape": list(a.shape), "dtype": str(a.dtype), "key_impl": k, "fill": f}
                   for a, k, f in zip(arrays, keys, fills)],
    }
    head = json.dumps(header).encode()
    atomic_write(path, MAGIC + len(head).to_bytes(8, "little") + head + payload)
    return Path(path)


def _encode(a: np.ndarray):
    """``(stored, fill)``: ``a`` and ``None``, or, where one bit pattern mostly fills a large array,
    ``{"mask": packed bits where it stands, "rest": the other elements' bits}`` and that pattern."""
    if a.nbytes < _FILL_MIN_BYTES or a.dtype.kind not in "fiu" or a.dtype.itemsize not in (1, 2, 4, 8):
        return a, None
    bits = np.ascontiguousarray(a).reshape(-1).view(f"u{a.dtype.itemsize}")
    values, counts = np.unique(bits[::max(1, bits.size // _FILL_SAMPLE)], return_counts=True)
    if counts.max() < _FILL_MIN_SHARE * counts.sum():
        return a, None
    fill = values[np.argmax(counts)]
    at_fill = bits == fill
    return {"mask": np.packbits(at_fill), "rest": bits[~at_fill]}, int(fill)


def _decode(stored, spec: dict) -> np.ndarray:
    """The array that :func:`_encode` stored as ``stored``, bit for bit."""
    if spec.get("fill") is None:
        return np.asarray(stored)
    dtype, shape = np.dtype(spec["dtype"]), tuple(spec["shape"])
    size = int(np.prod(shape))
    bits = np.full(size, spec["fill"], f"u{dtype.itemsize}")
    bits[~np.unpackbits(stored["mask"], count=size).astype(bool)] = stored["rest"]
    return bits.view(dtype).reshape(shape)


def read_arrays(path) -> list[np.ndarray]:
    """A checkpoint's arrays as NumPy arrays, in leaf order (PRNG keys as their key data)."""
    header, payload = _read(path)
    data = serialization.msgpack_restore(payload)
    return [_decode(data[str(i)], spec) for i, spec in enumerate(header["leaves"])]


def _read(path):
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"cannot read checkpoint {path}: {e.strerror or e}") from e
    if not blob.startswith(MAGIC) or len(blob) < len(MAGIC) + 8:
        raise CheckpointError(f"{path} is not a jaxfrenet checkpoint (bad header)")
    n = int.from_bytes(blob[len(MAGIC):len(MAGIC) + 8], "little")
    start = len(MAGIC) + 8
    try:
        header = json.loads(blob[start:start + n])
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupt: unreadable header") from e
    version = header.get("version") if isinstance(header, dict) else None
    if not isinstance(version, int):
        raise CheckpointError(f"checkpoint {path} is corrupt: its header has no format version")
    if version > VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {version}; this jaxfrenet "
                              f"({jaxfrenet.__version__}) reads versions up to {VERSION}: upgrade jaxfrenet to load it")
    payload = blob[start + n:]
    if hashlib.sha256(payload).hexdigest() != header.get("sha256"):
        raise CheckpointError(f"checkpoint {path} is corrupt: its checksum does not match "
                              f"(truncated or altered file; {len(payload)} payload bytes)")
    return header, payload


def load_checkpoint(path, template):
    """Restores a state shaped like ``template`` from ``path``; returns ``(state, meta)``.

    Raises :class:`CheckpointError` if the file is corrupt or holds a differently shaped state.
    """
    header, payload = _read(path)
    specs = header["leaves"]
    leaves, treedef = jax.tree.flatten(template)
    if len(specs) != len(leaves):
        raise CheckpointError(f"checkpoint {path} holds {len(specs)} arrays; this configuration's state has "
                              f"{len(leaves)} (was it written by another algorithm or configuration?)")
    data = serialization.msgpack_restore(payload)
    out = []
    for i, (spec, ref) in enumerate(zip(specs, leaves)):
        a = _decode(data[str(i)], spec)
        if spec["key_impl"] is not None:
            x = jax.random.wrap_key_data(jnp.asarray(a), impl=spec["key_impl"])
            ref_shape = ref.shape
        else:
            x = jnp.asarray(a)
            ref_shape = ref.shape
        if tuple(x.shape) != tuple(ref_shape) or (spec["key_impl"] is None and x.dtype != ref.dtype):
            raise CheckpointError(f"checkpoint {path}: array {i} is {spec['dtype']}{tuple(spec['shape'])}, "
                                  f"the configuration expects {ref.dtype}{tuple(ref_shape)}")
        out.append(x)
    return jax.tree.unflatten(treedef, out), {**header["meta"], "written_by": header.get("written_by")}


def list_checkpoints(run_dir) -> list[Path]:
    """The periodic checkpoints of a run (``ckpt-<chunk>.jfc``), oldest first.

    Other files there (a user's ``ckpt-final.jfc``, say) are not the run's and are left alone.
    """
    d = Path(run_dir) / "checkpoints"
    ours = [p for p in d.glob("ckpt-*.jfc") if p.stem[5:].isdigit()] if d.exists() else []
    return sorted(ours, key=lambda p: int(p.stem[5:]))


def latest_checkpoint(run_dir) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def best_checkpoint(run_dir) -> Path | None:
    p = Path(run_dir) / "checkpoints" / "best.jfc"
    return p if p.exists() else None


def policy_state(state, batch_dims: int = 1):
    """``state`` with every replay buffer's storage cut to zero slots: what a policy needs.

    The best checkpoint (``best.jfc``) is written from this, so an off-policy
    run does not write its replay buffer (up to gigabytes) twice.  Works on
    arrays and on ``jax.ShapeDtypeStruct`` templates alike (through
    ``jax.eval_shape``).  ``batch_dims``: the leading axes before a buffer's
    slot axis (1: the seed axis of the trainer's vmapped state).
    """
    cut = lambda d: jax.lax.slice_in_dim(d, 0, 0, axis=batch_dims)

    def slim(x):
        if isinstance(x, ReplayBuffer):
            return x._replace(data=jax.tree.map(cut, x.data))
        if isinstance(x, FrameReplay):
            return x._replace(transitions=slim(x.transitions), rows=cut(x.rows), first=cut(x.first), age=cut(x.age))
        return x

    is_buffer = lambda x: isinstance(x, (ReplayBuffer, FrameReplay))
    apply = lambda s: jax.tree.map(slim, s, is_leaf=is_buffer)
    if all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(state)):
        return jax.eval_shape(apply, state)
    return apply(state)


def load_run(run_dir, which: str = "best"):
    """Every seed's policy state of a run directory, for evaluation.

    Returns ``(states, cfg, (env, env_params, spec, algo_config))`` where
    ``states`` is the checkpoint's runner state with a leading seed axis of
    ``cfg.num_seeds`` (of every member of a sweep, configuration-major; its
    replay buffers cut to zero slots) and ``cfg`` the
    run's resolved (upgraded) configuration.  ``which`` is ``"best"``
    (``best.jfc``, falling back to the last checkpoint) or ``"last"``.
    """
    run_dir = Path(run_dir)
    cfg = C.load_saved(run_dir)               # validated against the schema, as a resume is
    path = chosen_checkpoint(run_dir, which)
    if path is None:
        raise CheckpointError(f"run {run_dir} has no checkpoint in {run_dir / 'checkpoints'}")
    env, params, spec, acfg, learner = build(cfg)
    # A sweep's members differ from seeds only in traced hyper-parameters: the shapes are the seeds'.
    template = jax.eval_shape(jax.vmap(learner.init), member_keys(cfg))
    if path.name == "best.jfc":
        template = policy_state(template)
    state, meta = load_checkpoint(path, template)
    return policy_state(state), cfg, (env, params, spec, acfg)


def chosen_checkpoint(run_dir, which: str = "best") -> Path | None:
    """``best.jfc`` (``which="best"``, falling back to the last checkpoint) or the last one."""
    return (best_checkpoint(run_dir) if which == "best" else None) or latest_checkpoint(run_dir)


def load_agent(run_dir, which: str = "best", seed_index: int = 0, deterministic: bool = True):
    """A trained agent from a run directory.

    Returns ``(policy, env, env_params, cfg)`` where ``policy(state, obs, key)
    -> action`` is the learner's deterministic evaluation policy, or with
    ``deterministic=False`` its exploring one (the policy that produced its
    training episodes: Gaussian samples, DDPG's action noise, DQN's final
    epsilon).  ``which`` is ``"best"`` (falling back to the last) or ``"last"``;
    ``seed_index`` picks one of a ``num_seeds`` run's seeds (of a sweep: member
    ``config * num_seeds + seed``).
    """
    states, cfg, (env, params, spec, acfg) = load_run(run_dir, which)
    if not 0 <= seed_index < num_members(cfg):
        raise CheckpointError(f"run {run_dir} trained {num_members(cfg)} member(s) (seeds, times a sweep's "
                              f"configurations): seed_index {seed_index} is out of range")
    one = jax.tree.map(lambda x: x[seed_index], states)
    act = spec.make_policy(one, acfg, env, deterministic=deterministic)
    return (lambda s, obs, key: act(obs, key)), env, params, cfg


def build(cfg, mesh=None):
    """``(env, env_params, learner spec, algo config, learner)`` of a resolved config.

    The spec is :func:`jaxfrenet.agents.get_learner`'s (``make_learner``, ``make_policy``, ...).
    """
    env = C.make_env(cfg, mesh)
    params = C.env_params(cfg, env)
    spec = C.learner(cfg.algo_name)
    acfg = C.algo_config(cfg)
    return env, params, spec, acfg, make_learner(spec, acfg, env, params)


def make_learner(spec, acfg, env, env_params):
    """``spec.make_learner`` on ``env``, given the demonstrator ``acfg.demo`` names (DDPG's).

    A learner refuses a config it cannot build on ``env`` with a ``ValueError`` naming the field
    (``obs_storage=frames`` on an env without a window observation, a replay over
    ``max_replay_gib``): that is the user's, a :class:`~jaxfrenet.config.ConfigError`.  Building
    traces nothing, so no error of the learner's code is mistaken for one.
    """
    demo = demonstrator(acfg, env, env_params)
    try:
        return spec.make_learner(acfg, env, env_params, *(() if demo is None else (demo,)))
    except C.ConfigError:
        raise
    except ValueError as e:
        raise C.ConfigError(f"bad algo setting: {e}") from None


def demonstrator(acfg, env, env_params):
    """The baseline that drives DDPG's demonstrating envs, ``act(env_state) -> [demo_envs, A]``, or None.

    ``acfg.demo``: ``"safe"`` / ``"agile"`` name a baseline of
    :mod:`jaxfrenet.agents.baselines`; ``"auto"`` is ``"safe"`` where the
    baselines drive ``env`` (the paper preset's continuous trajectories) and
    none elsewhere; a config without ``demo`` (every other learner) has none.
    """
    name = getattr(acfg, "demo", "none")
    if name == "auto":
        name = "safe" if getattr(env, "action_is_trajectory", False) else "none"
    num_demo = ddpg.demo_envs(acfg) if name in ("safe", "agile") else 0
    if num_demo == 0:
        return None
    baseline = baselines.make_policy(env, env_params, name)
    return lambda env_state: baseline(env_slice(env_state, slice(0, num_demo)))


def seed_keys(cfg):
    """One PRNG key per trained seed: seeds ``seed .. seed + num_seeds - 1``."""
    return jax.vmap(jax.random.key)(jnp.arange(cfg.seed, cfg.seed + cfg.num_seeds))


def num_members(cfg) -> int:
    """The runs a run directory trains at once: its seeds, times its sweep's configurations."""
    return max(1, len(C.sweep_grid(cfg))) * int(cfg.num_seeds)


def member_keys(cfg):
    """One PRNG key per member (:mod:`jaxfrenet.sweep`): the seeds' keys, repeated for each configuration."""
    keys = seed_keys(cfg)
    repeats = num_members(cfg) // int(cfg.num_seeds)
    return keys if repeats == 1 else keys[jnp.tile(jnp.arange(int(cfg.num_seeds)), repeats)]


__all__ += ["build", "make_learner", "demonstrator", "seed_keys", "load_run", "num_members", "member_keys"]
