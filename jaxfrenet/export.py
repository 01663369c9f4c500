"""Export a trained policy as a ``jax.export`` artifact that runs with jax alone.

    python -m jaxfrenet.export runs/ddpg-paper-…                 # -> runs/…/export/
    python -m jaxfrenet.export runs/x which=last seed_index=2 out=policy/ platforms=cpu,cuda

Writes ``policy.jaxexport`` (the serialized StableHLO of the deterministic
evaluation policy, ``obs [b, *obs_shape] float32 -> action [b, *action_shape]``,
for any batch size ``b``) and ``policy.json`` (the observation and action
spec, the run and checkpoint it came from, and the jax version that wrote it).
Loading needs jax, numpy and flatbuffers (jax's serialization format), not jaxfrenet or flax::

    import jax, numpy as np
    policy = jax.export.deserialize(open("policy.jaxexport", "rb").read())
    action = policy.call(np.zeros((1, 30, 30), np.float32))
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxfrenet import commands
from jaxfrenet import config as C
from jaxfrenet import runs as R

__all__ = ["export_policy", "load_exported", "main"]

USAGE = """usage: python -m jaxfrenet.export RUN_DIR [key=value ...]

Writes RUN_DIR/export/policy.jaxexport and policy.json: the run's deterministic policy,
runnable with jax alone (jax.export.deserialize(...).call(obs)).

  which=best         best (best.jfc, else the last checkpoint) or last
  seed_index=0       which seed of a num_seeds run
  out=RUN_DIR/export the output directory
  platforms=cpu      comma-separated lowering platforms (cpu, cuda, rocm, tpu)
"""
KEYS = {"which": "best", "seed_index": "0", "out": None, "platforms": "cpu"}
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


def export_policy(run_dir, out_dir=None, *, which: str = "best", seed_index: int = 0,
                  platforms: tuple[str, ...] = ("cpu",)) -> Path:
    """Writes the policy artifact and its spec into ``out_dir``; returns the artifact's path."""
    if which not in ("best", "last"):
        raise C.ConfigError(f"bad value {which!r} for which: choose best or last")
    bad = [p for p in platforms if p not in PLATFORMS]
    if bad or not platforms:
        raise C.ConfigError(f"bad platforms {','.join(platforms)!r}: choose from {', '.join(PLATFORMS)}")
    run_dir = Path(run_dir)
    policy, env, _, cfg = R.load_agent(run_dir, which, seed_index=seed_index, deterministic=True)
    key = jax.random.key(0)             # unused by the deterministic policies; fixed so the program is pure
    fn = jax.jit(lambda obs: policy(None, obs, key))
    batch = jax.export.symbolic_shape("b")[0]
    obs_spec = jax.ShapeDtypeStruct((batch, *env.observation_shape), jnp.float32)
    exported = jax.export.export(fn, platforms=tuple(platforms))(obs_spec)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "export"
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "policy.jaxexport"
    R.atomic_write(path, bytes(exported.serialize()))
    space = env.action_space
    action = {"shape": list(env.action_shape), "dtype": str(jnp.dtype(space.dtype))}
    if env.num_actions is not None:
        action["n"] = int(env.num_actions)
    else:
        action.update(low=float(space.low), high=float(space.high))
    checkpoint = R.chosen_checkpoint(run_dir, which)
    spec = {
        "format": "jax.export", "call": "policy(obs[b, *observation.shape]) -> action[b, *action.shape]",
        "observation": {"shape": list(env.observation_shape), "dtype": "float32", "low": -1.0, "high": 1.0},
        "action": action,
        "out_avals": [str(a) for a in exported.out_avals],
        "algo": str(cfg.algo_name), "preset": env.preset, "action_mode": env.action_mode,
        "run_dir": str(run_dir), "checkpoint": checkpoint.name, "seed_index": int(seed_index),
        "platforms": list(exported.platforms), "jax": jax.__version__,
        "command": C.command_line(cfg),
    }
    R.atomic_write(out_dir / "policy.json", json.dumps(spec, indent=1) + "\n")
    return path


def load_exported(path):
    """``policy(obs) -> action`` from an artifact written by :func:`export_policy`."""
    return jax.export.deserialize(bytearray(Path(path).read_bytes())).call


def _parse(args):
    if not args or "=" in args[0]:
        raise C.ConfigError("give the run directory first: python -m jaxfrenet.export RUN_DIR [key=value ...]")
    values = C.key_values(args[1:], KEYS, "which=last")
    try:
        seed_index = int(values["seed_index"])
    except ValueError:
        raise C.ConfigError(f"bad value {values['seed_index']!r} for seed_index: expected int") from None
    platforms = tuple(p.strip() for p in values["platforms"].split(",") if p.strip())
    return Path(args[0]), values["out"], values["which"], seed_index, platforms


def main(argv=None) -> int:
    return commands.run(argv, USAGE, _main)


def _main(args: list[str]) -> int:
    run_dir, out, which, seed_index, platforms = _parse(args)
    path = export_policy(run_dir, out, which=which, seed_index=seed_index, platforms=platforms)
    print(f"wrote {path} and {path.with_name('policy.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
