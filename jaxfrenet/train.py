"""``python -m jaxfrenet.train``: train an agent from the command line.

    python -m jaxfrenet.train algo=ddpg                 # the default job
    python -m jaxfrenet.train algo=ppo env.preset=reference num_envs=1024 total_timesteps=2e6 \\
        seed=3 num_seeds=4 run_dir=runs/x algo.learning_rate=3e-4
    python -m jaxfrenet.train resume=runs/x             # continue from the last checkpoint
    python -m jaxfrenet.train --help                     # every key, its default and meaning

Training runs as jitted chunks of updates (``chunk_updates`` each; the
learner's ``update`` scanned) inside a short Python loop that logs a row of
``metrics.csv`` per chunk, updates the progress bar and writes checkpoints.
``num_seeds > 1`` trains the seeds at once with ``vmap``; a sweep
(``sweep.algo.<field>=[...]``, :mod:`jaxfrenet.sweep`) trains every
configuration of its grid times every seed at once, in one program.  The run
directory layout is described in :mod:`jaxfrenet.runs`; the loop's parts (the run's
log, validation, the summary, signals and the hang watchdog) are in :mod:`jaxfrenet.training`.

Resuming restores the whole runner state (parameters, optimiser and replay
buffer, environments, PRNG keys) and replays the same chunk schedule, so an
interrupted run, resumed, ends with the same parameters and metrics as an
uninterrupted one.  Ctrl-C (or SIGTERM, as a cluster scheduler sends it) writes a
checkpoint after the chunk in flight and exits with status 130 (143 for SIGTERM).
Bad input exits with status 2 and one line on stderr; non-finite parameters stop the run
(status 3, one line) without saving them; a chunk that hangs with the process idle ends it
(status 124, one line naming the resume command; ``hang_after_s``), and ``supervise=true``
restarts it from its last checkpoint by itself.
"""
from __future__ import annotations

import contextlib
import functools
import math
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException
from tqdm import tqdm

from jaxfrenet import commands
from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet import sweep as SW
from jaxfrenet.multihost import any_process, start_distributed, to_host
from jaxfrenet.training import supervisor
from jaxfrenet.training.runlog import EPISODE_COLUMNS, EpisodeLog, MetricsLog, chunk_metrics
from jaxfrenet.training.safety import (
    Diverged,
    Interrupt,
    RunDirLock,
    Watchdog,
    end_hung_run,
    finite_per_seed,
    nonfinite_losses,
)
from jaxfrenet.training.summary import finish, one_line
from jaxfrenet.training.validation import Evaluator

__all__ = ["main", "run", "train", "resolve", "start", "wants_distributed", "early_flag"]

# Keys that may change when resuming (they do not change what is computed).
RESUMABLE_OVERRIDES = ("progress", "tensorboard", "eval_scenarios", "resume", "hang_after_s", "supervise")
STEPS_PER_CHUNK = 100_000


def _default_run_dir(cfg) -> str:
    """``runs/<algo>-<preset>-<time>``, with a ``-2``, ``-3``, ... suffix where that name exists."""
    base = f"runs/{cfg.algo_name}-{cfg.env.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    name, k = base, 1
    while Path(name).exists():
        k += 1
        name = f"{base}-{k}"
    return name


def resolve(args: list[str]):
    """``(cfg, resuming)`` for command-line arguments (``resume=<dir>`` reloads that run's config)."""
    overrides = dict(a.split("=", 1) for a in args if "=" in a)
    resume = overrides.get("resume", "")
    if not resume:
        cfg = C.parse(args)
        if not cfg.run_dir:
            cfg.run_dir = _default_run_dir(cfg)
        return cfg, False
    bad = [k for k in overrides if k not in RESUMABLE_OVERRIDES]
    if bad:
        raise C.ConfigError(f"resume continues a run with its own config; {bad[0]!r} cannot change "
                            f"(allowed with resume: {', '.join(k for k in RESUMABLE_OVERRIDES if k != 'resume')})")
    try:
        cfg = C.load_saved(resume, [f"{k}={v}" for k, v in overrides.items() if k != "resume"])
    except C.ConfigError as e:
        raise C.ConfigError(f"cannot resume: {e}") from None
    cfg.run_dir = str(resume)
    return cfg, True



def run(overrides=(), out=sys.stdout) -> dict:
    """The command from Python: ``run(["algo=ppo", "total_timesteps=1e6"])`` -> the run's summary.

    Takes the command's ``key=value`` overrides (``resume=<run_dir>`` included);
    raises :class:`~jaxfrenet.config.ConfigError` on bad input.
    """
    cfg, resuming = start(list(overrides))
    return train(cfg, resuming, out)


def start(args: list[str]):
    """:func:`resolve`, after starting ``jax.distributed`` where the config asks for it (``distributed``).

    ``jax.distributed.initialize()`` must run before anything touches a JAX backend, and
    building the config's schema does (it builds an env for its defaults), so ``distributed``
    is read first from the command line or, for ``resume=<dir>``, from the saved config.yaml
    (:func:`wants_distributed`).
    """
    distributed = wants_distributed(args)
    if distributed:
        start_distributed()
    cfg, resuming = resolve(args)
    if bool(cfg.distributed) != distributed:   # the two readings of one config disagree: our bug
        raise RuntimeError(f"distributed read as {distributed} before the config was resolved, "
                           f"{cfg.distributed} after")
    return cfg, resuming


def wants_distributed(args: list[str]) -> bool:
    """``distributed`` of the config ``args`` resolve to, read without touching a JAX backend."""
    return early_flag(args, "distributed")


def early_flag(args: list[str], key: str) -> bool:
    """The bool run key ``key`` (``distributed``, ``supervise``) of the config ``args`` resolve to,
    read without touching a JAX backend: from the command line or, for ``resume=<dir>``, the
    saved config.yaml (a key given with the resume wins, where it may be).

    Where it cannot be read (a bad value, a missing config.yaml) it is False, and
    :func:`resolve` then reports the mistake.
    """
    overrides = dict(a.split("=", 1) for a in args if "=" in a)
    node = OmegaConf.structured(C.TrainConfig)     # the run's own keys, typed, without the env and learner
    try:
        value = {}
        if overrides.get("resume"):
            saved = OmegaConf.load(Path(overrides["resume"]) / "config.yaml")
            value = {key: saved.get(key, False)}
        if key in overrides:
            value = OmegaConf.from_dotlist([f"{key}={overrides[key]}"])
        return bool(OmegaConf.merge(node, value)[key])
    except (OSError, ValueError, AttributeError, OmegaConfBaseException):
        return False


def train(cfg, resuming: bool = False, out=sys.stdout) -> dict:
    """Runs (or resumes) the training a resolved config describes; returns the summary.

    SIGINT at any point (compiling included) lets the chunk in flight finish,
    writes a checkpoint and returns ``{"interrupted": True}``.
    """
    hung = functools.partial(end_hung_run, Path(cfg.run_dir))
    # On a CPU backend a chunk in progress keeps a core busy, so one that sits idle is hung even before
    # any chunk has finished; elsewhere the host may idle while the device computes.
    watch_first = jax.default_backend() == "cpu"
    with Interrupt() as stop, RunDirLock(Path(cfg.run_dir)), \
            Watchdog(hung, float(cfg.hang_after_s), watch_first=watch_first) as watchdog:
        return _train(cfg, resuming, out, stop, watchdog)


def _train(cfg, resuming, out, stop, watchdog) -> dict:
    run_dir = Path(cfg.run_dir)
    # Multi-host: every process computes (and takes part in every collective), process 0 writes
    # the run dir, which the processes share (a resume reads it on every host).
    writer, multi_process = jax.process_index() == 0, jax.process_count() > 1
    mesh = C.make_mesh(cfg)
    env, params, spec, acfg, learner = R.build(cfg, mesh)
    num_updates = learner.num_updates
    if num_updates < 1:
        raise C.ConfigError(f"total_timesteps={acfg.total_timesteps} is less than one update "
                            f"({learner.steps_per_update} environment steps)")
    chunk = int(cfg.chunk_updates) or max(1, round(STEPS_PER_CHUNK / learner.steps_per_update))
    chunk = min(chunk, num_updates)
    cfg.chunk_updates = chunk                      # recorded, so that a resumed run replays the same chunks
    num_chunks = math.ceil(num_updates / chunk)
    if C.sweep_grid(cfg):
        # Every configuration x seed in one program; shapes as for that many seeds.
        sweep = SW.Sweep(cfg, spec, acfg, env, params)
        keys, init_all, update_all, guard = sweep.keys, sweep.init, sweep.update, sweep.refusing_structure
    else:
        sweep = None
        keys, init_all, update_all = R.seed_keys(cfg), jax.vmap(learner.init), jax.vmap(learner.update)
        guard = contextlib.nullcontext
    members = R.num_members(cfg)
    init = jax.jit(init_all)
    ckpt_dir = run_dir / "checkpoints"

    start_chunk, wall_before, best = 0, 0.0, None
    if resuming:
        path = R.latest_checkpoint(run_dir)
        if path is None:
            raise R.CheckpointError(f"cannot resume {run_dir}: no checkpoint in {ckpt_dir}")
        with guard():
            template = jax.eval_shape(init_all, keys)
        state, meta = R.load_checkpoint(path, template)
        start_chunk, wall_before, best = meta["chunk"], meta["wall_s"], meta.get("best")
        print(f"resuming {run_dir} from {path.name} (chunk {start_chunk}/{num_chunks})", file=out)
        changed = R.software_differences(meta.get("written_by"))
        if changed:
            print(f"warning: {path.name} was written by other software or hardware ({'; '.join(changed)}): "
                  "the resumed run will not be bit-identical to an uninterrupted one", file=sys.stderr)
    else:
        if (run_dir / "config.yaml").exists() and R.latest_checkpoint(run_dir) is not None:
            raise C.ConfigError(f"run_dir {str(run_dir)!r} already holds a run; resume it with resume={run_dir} "
                                "or choose another run_dir")
        with guard():
            state = init(keys)
        if writer:
            run_dir.mkdir(parents=True, exist_ok=True)
            R.atomic_write(run_dir / "config.yaml", R.software_comment() + OmegaConf.to_yaml(cfg))

    def run_chunk(state, n):
        return jax.lax.scan(lambda s, _: update_all(s), state, None, length=n)

    t0 = time.perf_counter()
    compiled = {}
    finite_fn = jax.jit(finite_per_seed)

    def chunk_fn(n):
        if n not in compiled:
            compiled[n] = jax.jit(run_chunk, static_argnums=1).lower(state, n).compile()
        return compiled[n]

    print(f"compiling {cfg.algo_name} ({num_updates} updates of {learner.steps_per_update} env steps, "
          f"{num_chunks} chunks) ...", file=out, flush=True)
    with guard():
        chunk_fn(chunk)
    compile_s = time.perf_counter() - t0
    log = MetricsLog(run_dir, members, start_chunk if resuming else None, cfg.tensorboard, sweep, write=writer)
    episode_log = EpisodeLog(run_dir, start_chunk if resuming else None, members, write=writer)
    steps_total = num_updates * learner.steps_per_update
    bar = None
    if cfg.progress:
        bar = tqdm(total=steps_total, initial=min(start_chunk * chunk, num_updates) * learner.steps_per_update,
                   unit="step", unit_scale=True, dynamic_ncols=True, file=sys.stderr,
                   desc=f"{cfg.algo_name}/{cfg.env.preset}")

    evaluator = Evaluator(cfg, env, params, spec, acfg, num_chunks, members)
    best_agent = None                              # the policy state of best.jfc, once this process wrote it

    def checkpoint(c, wall):
        meta = {"chunk": c, "update": min(c * chunk, num_updates), "wall_s": wall, "best": best,
                "algo": cfg.algo_name, "env_steps": min(c * chunk, num_updates) * learner.steps_per_update}
        R.save_checkpoint(ckpt_dir / f"ckpt-{c:06d}.jfc", state, meta)     # every process: it gathers
        if writer:
            for old in R.list_checkpoints(run_dir)[:-cfg.keep_checkpoints]:
                old.unlink(missing_ok=True)

    wall = saved_at = wall_before
    validation_s = 0.0                             # this process's validation time (compilation included), not in wall
    interrupted = False
    for c in range(start_chunk, num_chunks):
        n = min(chunk, num_updates - c * chunk)
        t = time.perf_counter()
        watchdog.start_chunk()
        state, metrics = chunk_fn(n)(state)
        metrics = to_host(metrics)                 # [chunk updates, seeds, ...] on every process
        watchdog.end_chunk()
        dt = time.perf_counter() - t
        wall += dt
        row = {"chunk": c + 1, "update": c * chunk + n, "wall_s": round(wall, 3), "chunk_s": round(dt, 3),
               "steps_per_s": round(n * learner.steps_per_update / dt, 1)}
        row.update(chunk_metrics(metrics))
        if sweep is not None:                      # losses, learning rate ... per configuration too
            row.update(sweep.metric_columns(metrics, skip=("episodes", "env_steps", *EPISODE_COLUMNS)))
        row["env_steps"] = (c * chunk + n) * learner.steps_per_update
        finite = to_host(finite_fn(state))
        losses = nonfinite_losses(metrics)
        if not finite.all() or losses:
            log.add(row)
            log.close()
            last = R.latest_checkpoint(run_dir)
            what = (f"non-finite parameters after chunk {c + 1} (seed index {np.flatnonzero(~finite).tolist()}): "
                    f"the run stopped without saving them" if not finite.all() else
                    f"non-finite {', '.join(losses)} in chunk {c + 1}: the run stopped without saving its state")
            raise Diverged(f"{what}; its last good checkpoint is {last.name if last else 'none'} and best.jfc is "
                           f"unchanged. Lower the learning rate or clip gradients, and start a new run")
        if row.get("invalid_actions", 0) > 0:
            print(f"warning: chunk {c + 1}: {row['invalid_actions']:.0f} NaN actions a seed (mean) were "
                  f"replaced by the hold action (metrics.csv: invalid_actions)", file=out)
        episode_log.add(c + 1, metrics)
        if evaluator.validating:
            t = time.perf_counter()
            row.update(evaluator.validate(state) if c + 1 in evaluator.chunks else evaluator.blank())
            validation_s += time.perf_counter() - t
            score = (row[evaluator.column],)       # mean over seeds; NaN where this chunk was not validated
        else:
            score = (row.get("success_rate", float("nan")), row.get("episode_return", float("nan")))
        log.add(row)
        if all(math.isfinite(x) for x in score) or not evaluator.validating:
            score = tuple(-math.inf if not math.isfinite(x) else x for x in score)
            if best is None or score > tuple(best["score"]):
                best = {"score": list(score), "chunk": c + 1, "by": evaluator.criterion}
                best_agent = R.policy_state(state)
                R.save_checkpoint(ckpt_dir / "best.jfc", best_agent,
                                  {"chunk": c + 1, "score": list(score), "by": evaluator.criterion,
                                   "policy_only": True})
        if bar is not None:
            bar.update(n * learner.steps_per_update)
            post = {"sps": f"{row['steps_per_s']:,.0f}", "ret": f"{row.get('episode_return', float('nan')):.1f}",
                    "succ": f"{row.get('success_rate', float('nan')):.2f}"}
            if best is not None and evaluator.validating:
                post["best"] = f"{best['score'][0]:.1f}@{best['chunk']}"     # validation score and chunk
            bar.set_postfix(post)
        last = c + 1 == num_chunks
        save, halt = last or stop.requested or wall - saved_at >= cfg.checkpoint_every_s, stop.requested
        if multi_process:
            # Each process has its own clock and gets its own signals, but saving is a collective
            # (the state is gathered): all save, and all stop, where any process would.
            save, halt = any_process(save, halt)
        if save:
            checkpoint(c + 1, wall)
            saved_at = wall
        if halt and not last:
            interrupted = True
            break
    if bar is not None:
        bar.close()
    log.close()
    if interrupted:
        print(f"interrupted: checkpoint written to {ckpt_dir}; continue with "
              f"python -m jaxfrenet.train resume={run_dir}", file=out)
        return {"interrupted": True, "signal": stop.signum}

    if best_agent is None and best is not None:    # resumed after best.jfc was written: read it back
        template = R.policy_state(jax.eval_shape(init_all, keys))
        best_agent, _ = R.load_checkpoint(ckpt_dir / "best.jfc", template)
    # The training episodes' order survives an update only where it is one step of every env.
    one_step = learner.steps_per_update == getattr(acfg, "num_envs", None)
    ma = episode_log.moving_average(learner.steps_per_update) if one_step else None
    summary = finish(cfg, env, acfg, evaluator, state, (best, best_agent), log, wall, compile_s, validation_s,
                      run_dir, num_chunks, ma, sweep, write=writer)
    if sweep is not None:
        print(f"sweep: {sweep.num_configs} configurations x {sweep.num_seeds} seed(s), ranked by "
              f"{summary['sweep']['ranked_by']} (mean [95% interval over seeds]):", file=out)
        print(SW.markdown(summary["sweep"]["table"], sweep.fields), file=out)
    print(one_line(summary), file=out)
    return summary


def main(argv: list[str] | None = None) -> int:
    """``python -m jaxfrenet.train``: the exit status (0; 2 bad input; 3 diverged; 124 hung; 128 + signal)."""
    return commands.run(argv, C.help_text, _supervised, needs_args=False)


def _supervised(args: list[str]) -> int:
    """``supervise=true``: the training runs in a child process that a hang restarts
    (:mod:`jaxfrenet.training.supervisor`); otherwise it runs here."""
    if not supervisor.is_child() and early_flag(args, "supervise"):
        cfg, resuming = resolve(args)          # the supervisor trains nothing: its JAX backend may start
        return supervisor.supervise(args, cfg.run_dir, resuming, RESUMABLE_OVERRIDES)
    return _main(args)


def _main(args: list[str]) -> int:
    try:
        cfg, resuming = start(args)
        summary = train(cfg, resuming)
    except KeyboardInterrupt:
        print("aborted (second Ctrl-C): no checkpoint written for the chunk in flight", file=sys.stderr)
        return 130
    except Diverged as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    if summary.get("interrupted"):          # 128 + the signal, as a shell reports it: 130 SIGINT, 143 SIGTERM
        return 128 + int(summary.get("signal") or signal.SIGINT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
