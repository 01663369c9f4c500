"""``python -m jaxfrenet.train``: train an agent from the command line.

    python -m jaxfrenet.train algo=ddpg                 # the default job: ~7 min on 2 CPU cores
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
directory layout is described in :mod:`jaxfrenet.runs`.

Resuming restores the whole runner state (parameters, optimiser and replay
buffer, environments, PRNG keys) and replays the same chunk schedule, so an
interrupted run, resumed, ends with the same parameters and metrics as an
uninterrupted one.  Ctrl-C (or SIGTERM, as a cluster scheduler sends it) writes a
checkpoint after the chunk in flight and exits with status 130 (143 for SIGTERM).
Bad input exits with status 2 and one line on stderr; non-finite parameters stop the run
(status 3, one line) without saving them; a chunk that hangs with the process idle ends it
(status 124, one line naming the resume command; ``hang_after_s``).
"""
from __future__ import annotations

import contextlib
import csv
import fcntl
import functools
import importlib.util
import io
import json
import math
import os
import signal
import socket
import statistics
import sys
import threading
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet import sweep as SW

# TensorBoard is optional (pip install "jaxfrenet[tensorboard]"), and tensorboardX imports torch
# where it is installed, which takes seconds: it is imported only by a run that writes events.
HAS_TENSORBOARD = importlib.util.find_spec("tensorboardX") is not None

__all__ = ["main", "train", "episode_moving_average"]

# Keys that may change when resuming (they do not change what is computed).
RESUMABLE_OVERRIDES = ("progress", "tensorboard", "eval_scenarios", "resume", "hang_after_s")
HANG_STATUS = 124              # the exit status of a run the watchdog ended
STEPS_PER_CHUNK = 100_000
# The paper's logs judge a run by the moving average of its training episodes'
# returns over 100 episodes (their monitor.csv "MA100").
MA_WINDOW = 100


class _Interrupt:
    """Turns SIGINT and SIGTERM (what a cluster scheduler sends) into a flag checked between chunks.

    A second signal aborts at once.  :attr:`signum` is the first signal received.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self):
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.requested:
            self._restore()
            raise KeyboardInterrupt
        self.requested, self.signum = True, signum

    def _restore(self):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)

    def __exit__(self, *exc):
        self._restore()
        return False


class _Watchdog:
    """Calls ``on_hang(elapsed, median)`` when a chunk stalls, from a daemon thread.

    A chunk stalls when it has run longer than ``after_s`` and ``factor`` times the median
    of the finished chunks while the process has used less than ``idle_cpu`` of one core
    over the last ``poll_s``: what the XLA-CPU deadlock looks like (every thread parked).
    A slow but busy chunk is never called hung.  Without a finished chunk there is no median
    and nothing is watched.
    """

    def __init__(self, on_hang, after_s: float, factor: float = 20.0, poll_s: float = 5.0,
                 idle_cpu: float = 0.02):
        self.on_hang, self.after_s, self.factor, self.poll_s, self.idle_cpu = on_hang, after_s, factor, poll_s, idle_cpu
        self.durations: list[float] = []
        self._started: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True, name="jaxfrenet-watchdog")

    def __enter__(self):
        if self.after_s > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        return False

    def start_chunk(self):
        self._started = time.monotonic()

    def end_chunk(self):
        if self._started is not None:
            self.durations.append(time.monotonic() - self._started)
        self._started = None

    def _watch(self):
        cpu, wall = time.process_time(), time.monotonic()
        while not self._stop.wait(self.poll_s):
            cpu_now, wall_now = time.process_time(), time.monotonic()
            busy = (cpu_now - cpu) / max(wall_now - wall, 1e-9)     # cores' worth of CPU since the last poll
            cpu, wall = cpu_now, wall_now
            started = self._started
            if started is None or not self.durations:
                continue
            elapsed, median = wall_now - started, statistics.median(self.durations)
            if elapsed > max(self.after_s, self.factor * median) and busy < self.idle_cpu:
                self.on_hang(elapsed, median)
                return


class Diverged(RuntimeError):
    """Training produced non-finite parameters: the run stopped without saving that state."""


def _finite_per_seed(state) -> jax.Array:
    """bool [num_seeds]: every floating-point leaf of each seed's policy state is finite."""
    ok = None
    for x in jax.tree.leaves(R.policy_state(state)):
        if jnp.issubdtype(x.dtype, jnp.floating):
            seed_ok = jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1)
            ok = seed_ok if ok is None else ok & seed_ok
    return ok


class _RunDirLock:
    """An exclusive ``fcntl`` lock on ``run_dir/.lock`` for the run's life (process 0 of a multi-host run).

    A second run or resume into a locked run dir fails at once, naming the process that holds it.
    Once held, temporaries that a killed writer left behind are removed.
    """

    def __init__(self, run_dir: Path):
        self.run_dir, self._file = Path(run_dir), None

    def __enter__(self):
        if jax.process_index() != 0:
            return self
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            f = open(self.run_dir / ".lock", "a+")
        except OSError as e:
            raise C.ConfigError(f"cannot use run_dir {str(self.run_dir)!r}: {e.strerror or e}") from None
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise C.ConfigError(f"run_dir {str(self.run_dir)!r} is in use by a live run ({holder}); wait for it "
                                "to end, or choose another run_dir") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        self._file = f
        for stale in [*self.run_dir.glob("*.tmp"), *self.run_dir.glob("checkpoints/*.tmp")]:
            stale.unlink(missing_ok=True)
        return self

    def __exit__(self, *exc):
        if self._file is not None:
            self._file.close()                 # closing releases the lock
        return False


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


# The episode statistics of a chunk's metrics, weighted by the episodes that ended.
EPISODE_COLUMNS = ("episode_return", "episode_length", "success_rate")


def _chunk_metrics(metrics: dict) -> dict:
    """Means over a chunk's updates and seeds (episode statistics weighted by episodes)."""
    out = {}
    episodes = np.asarray(metrics.get("episodes", np.zeros(1)), np.float64)
    per_seed_ep = episodes.sum(axis=0)
    for k, v in metrics.items():
        v = np.asarray(v, np.float64)
        if k in EPISODE_COLUMNS and "episodes" in metrics:
            w = np.where(np.isfinite(v), episodes, 0.0)
            num = np.nansum(np.where(np.isfinite(v), v, 0.0) * w, axis=0)
            den = w.sum(axis=0)
            per_seed = np.where(den > 0, num / np.maximum(den, 1e-12), np.nan)
            out[k] = float(np.nanmean(per_seed)) if np.isfinite(per_seed).any() else float("nan")
            out[k + "_per_seed"] = per_seed.tolist()
        elif k == "env_steps":
            out[k] = float(v[-1].mean())
        elif k == "episodes":
            out[k] = float(per_seed_ep.mean())
        else:
            with np.errstate(all="ignore"):
                out[k] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
    return out


def episode_moving_average(episodes, return_sums, window: int = MA_WINDOW):
    """The ``window``-episode moving average of training returns at the end of each update.

    ``episodes[t]`` episodes ended in update ``t``, their returns summing to
    ``return_sums[t]``.  The window holds the last ``window`` episodes to end;
    episodes that end in the same update end in no order, so where the window
    covers only part of an update, that part counts at the update's mean.
    Returns ``(ma [T], episodes ended by the end of each update [T])``, NaN
    until ``window`` episodes have ended.
    """
    n = np.asarray(episodes, np.float64)
    s = np.asarray(return_sums, np.float64)
    cn = np.concatenate([[0.0], np.cumsum(n)])
    cs = np.concatenate([[0.0], np.cumsum(s)])
    out = np.full(n.shape, np.nan)
    for t in np.flatnonzero(cn[1:] >= window):
        j = np.searchsorted(cn, cn[t + 1] - window, side="right") - 1    # the update partly inside
        inside = cn[t + 1] - cn[j + 1]
        out[t] = (cs[t + 1] - cs[j + 1] + (window - inside) * s[j] / n[j]) / window
    return out, cn[1:]


class _EpisodeLog:
    """``episodes.npz``: per update and seed, the training episodes that ended and their return sum.

    Rewound to the checkpoint on resume, like metrics.csv.  It lets a run be
    judged as the paper's logs judge theirs, by the MA100 of its training
    episodes (``summary.json``'s ``training_ma100``).  That needs the
    episodes' order, which an update keeps only where it is one step of every
    env (DQN, DDPG): an on-policy update ends thousands of episodes at once.
    """

    def __init__(self, run_dir: Path, resume_chunk: int | None, num_seeds: int):
        self.path = run_dir / "episodes.npz"
        self.chunk = np.zeros((0,), np.int32)
        self.episodes = np.zeros((0, num_seeds), np.float64)
        self.return_sum = np.zeros((0, num_seeds), np.float64)
        self.complete = True                       # holds every update of the run so far
        if resume_chunk is not None:
            if self.path.exists():
                with np.load(self.path) as z:
                    keep = z["chunk"] <= resume_chunk
                    self.chunk, self.episodes, self.return_sum = (z[k][keep] for k in ("chunk", "episodes",
                                                                                      "return_sum"))
            # A run saved before this log existed has none for its first chunks.
            self.complete = resume_chunk == 0 or (self.chunk.size > 0 and int(self.chunk.min()) == 1)

    def add(self, chunk: int, metrics: dict):
        if "episodes" not in metrics or "episode_return" not in metrics:
            return
        n = np.asarray(metrics["episodes"], np.float64).reshape(len(metrics["episodes"]), -1)
        ret = np.asarray(metrics["episode_return"], np.float64).reshape(n.shape)
        self.chunk = np.concatenate([self.chunk, np.full(len(n), chunk, np.int32)])
        self.episodes = np.concatenate([self.episodes, n])
        self.return_sum = np.concatenate([self.return_sum, np.where(n > 0, ret * n, 0.0)])
        buf = io.BytesIO()
        np.savez(buf, chunk=self.chunk, episodes=self.episodes, return_sum=self.return_sum)
        R.atomic_write(self.path, buf.getvalue())

    def moving_average(self, steps_per_update: int) -> dict | None:
        """``training_ma100`` of the summary (per seed), or None without a complete log."""
        if not self.complete or not len(self.chunk):
            return None
        per_seed = [episode_moving_average(self.episodes[:, i], self.return_sum[:, i])
                    for i in range(self.episodes.shape[1])]
        final = [float(ma[-1]) for ma, _ in per_seed]
        best = [float(np.nanmax(ma)) if np.isfinite(ma).any() else float("nan") for ma, _ in per_seed]
        at = [int((np.nanargmax(ma) + 1) * steps_per_update) if np.isfinite(ma).any() else None
              for ma, _ in per_seed]
        return {"window": MA_WINDOW, "episodes": [int(e[-1]) for _, e in per_seed], "final": final,
                "best": best, "best_at_env_steps": at}


def _cell(row: dict, key: str) -> float:
    """A metrics row's value as a float: rows hold floats, or strings read back from metrics.csv; "" is NaN."""
    v = row.get(key)
    return float("nan") if v is None or v == "" else float(v)


class _Log:
    """metrics.csv (rewound to the checkpoint on resume), TensorBoard, the learning curve."""

    def __init__(self, run_dir: Path, num_seeds: int, resume_chunk: int | None, tensorboard: bool, sweep=None):
        self.path = run_dir / "metrics.csv"
        self.num_seeds = num_seeds
        self.sweep = sweep                 # a sweep's per-member lists become per-configuration columns
        self.rows: list[dict] = []
        if resume_chunk is not None and self.path.exists():
            with open(self.path) as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["chunk"]) <= resume_chunk]
        self.fields: list[str] | None = list(self.rows[0].keys()) if self.rows else None
        self._rewrite()
        self.tb = None
        if tensorboard:
            if not HAS_TENSORBOARD:
                print("tensorboard=true, but tensorboardX is not installed: no events are written "
                      "(pip install 'jaxfrenet[tensorboard]', or tensorboard=false)", file=sys.stderr)
            else:
                # A resume opens a new events file that purges every step the earlier files logged
                # (events still in flight when a run was killed may be lost) and logs metrics.csv's
                # kept rows again: after any resume the events hold each row once, as metrics.csv.
                from tensorboardX import SummaryWriter
                self.tb = SummaryWriter(str(run_dir), purge_step=0 if resume_chunk is not None else None)
                for row in self.rows:
                    self._log_scalars(row)

    def _rewrite(self):
        if self.fields is None:
            return
        lines = [",".join(self.fields)] + [",".join(str(r[k]) for k in self.fields) for r in self.rows]
        R.atomic_write(self.path, "\n".join(lines) + "\n")

    def add(self, row: dict):
        flat = {}
        for k, v in row.items():
            if isinstance(v, list):
                key = k.replace('_per_seed', '')
                if self.sweep is not None:
                    flat.update(self._sweep_columns(key, v))
                elif self.num_seeds > 1:
                    for i, x in enumerate(v):
                        flat[f"{key}_seed{i}"] = x
            else:
                flat[k] = v
        if self.fields is None:
            self.fields = list(flat.keys())
        self.rows.append({k: flat.get(k, "") for k in self.fields})
        self._rewrite()
        if self.tb is not None:
            self._log_scalars(flat)
            self.tb.flush()

    def _sweep_columns(self, key: str, members: list) -> dict:
        """``key_cfg<c>`` (mean over the configuration's seeds), then ``key_cfg<c>_seed<s>`` for several seeds."""
        out, n = {}, self.sweep.num_seeds
        for c in range(self.sweep.num_configs):
            values = members[c * n:(c + 1) * n]
            out[SW.config_column(key, c)] = SW.nanmean(values)
            if n > 1:
                out.update(zip(SW.member_columns(key, c, n), values))
        return out

    def _log_scalars(self, row: dict):
        """One metrics row as TensorBoard scalars at its env step (values may be csv strings)."""
        step = int(float(row["env_steps"]))
        for k, v in row.items():
            try:
                v = float(v)
            except (TypeError, ValueError):
                continue
            if k != "chunk" and math.isfinite(v):
                self.tb.add_scalar(k, v, step)

    def close(self):
        if self.tb is not None:
            self.tb.close()

    def plot(self, path: Path, title: str):
        try:
            from matplotlib.figure import Figure      # no pyplot: leaves a notebook's backend alone
        except ImportError:
            return None
        if not self.rows:
            return None
        steps = np.asarray([float(r["env_steps"]) for r in self.rows])
        fig = Figure(figsize=(10, 3.4))
        axes = fig.subplots(1, 2)
        for ax, key, label in ((axes[0], "episode_return", "mean episode return"),
                               (axes[1], "success_rate", "success rate")):
            if self.sweep is not None:
                self._plot_sweep(ax, steps, key)
            else:
                seeds = [k for k in self.fields if k.startswith(key + "_seed")]
                for k in seeds:
                    ax.plot(steps, [_cell(r, k) for r in self.rows], lw=0.8, alpha=0.5)
                ax.plot(steps, [_cell(r, key) for r in self.rows], lw=2.0, color="k",
                        label="mean over seeds" if seeds else None)
            ax.set_xlabel("environment steps")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[1].set_ylim(-0.02, 1.02)
        if self.sweep is not None:
            axes[0].legend(fontsize=7)
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        return path

    def _plot_sweep(self, ax, steps, key):
        """One curve per configuration (mean over its seeds) in a band from its lowest to its highest seed."""
        n = self.sweep.num_seeds
        for c in range(self.sweep.num_configs):
            mean = [_cell(r, SW.config_column(key, c)) for r in self.rows]
            line, = ax.plot(steps, mean, lw=1.6, label=self.sweep.describe(c))
            if n > 1:
                seeds = np.asarray([[_cell(r, k) for k in SW.member_columns(key, c, n)] for r in self.rows])
                with warnings.catch_warnings():           # a chunk where no seed ended an episode
                    warnings.simplefilter("ignore", RuntimeWarning)
                    ax.fill_between(steps, np.nanmin(seeds, 1), np.nanmax(seeds, 1), color=line.get_color(),
                                    alpha=0.2, lw=0)


def run(overrides=(), out=sys.stdout) -> dict:
    """The command from Python: ``run(["algo=ppo", "total_timesteps=1e6"])`` -> the run's summary.

    Takes the command's ``key=value`` overrides (``resume=<run_dir>`` included);
    raises :class:`~jaxfrenet.config.ConfigError` on bad input.
    """
    cfg, resuming = resolve(list(overrides))
    return train(cfg, resuming, out)


def train(cfg, resuming: bool = False, out=sys.stdout) -> dict:
    """Runs (or resumes) the training a resolved config describes; returns the summary.

    SIGINT at any point (compiling included) lets the chunk in flight finish,
    writes a checkpoint and returns ``{"interrupted": True}``.
    """
    hung = functools.partial(_end_hung_run, Path(cfg.run_dir))
    with _Interrupt() as stop, _RunDirLock(Path(cfg.run_dir)), _Watchdog(hung, float(cfg.hang_after_s)) as watchdog:
        return _train(cfg, resuming, out, stop, watchdog)


def _end_hung_run(run_dir: Path, elapsed: float, median: float):
    """The watchdog's verdict: one line naming the hang and the resume command, then exit 124."""
    last = R.latest_checkpoint(run_dir)
    print(f"error: hang: a chunk has run {elapsed:.0f} s (median {median:.1f} s) with the process idle, "
          f"as in the XLA-CPU deadlock (docs/known-issues.md); the last checkpoint "
          f"{last.name if last else '(none)'} is intact: python -m jaxfrenet.train resume={run_dir}",
          file=sys.stderr, flush=True)
    os._exit(HANG_STATUS)                      # the main thread is parked inside XLA: end the process


def _train(cfg, resuming, out, stop, watchdog) -> dict:
    run_dir = Path(cfg.run_dir)
    mesh = C.make_mesh(cfg)
    env, params, module, acfg, learner = R.build(cfg, mesh)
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
        sweep = SW.Sweep(cfg, module, acfg, env, params)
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
        run_dir.mkdir(parents=True, exist_ok=True)
        R.atomic_write(run_dir / "config.yaml", R.software_comment() + OmegaConf.to_yaml(cfg))

    def run_chunk(state, n):
        return jax.lax.scan(lambda s, _: update_all(s), state, None, length=n)

    t0 = time.perf_counter()
    compiled = {}
    finite_fn = jax.jit(_finite_per_seed)

    def chunk_fn(n):
        if n not in compiled:
            compiled[n] = jax.jit(run_chunk, static_argnums=1).lower(state, n).compile()
        return compiled[n]

    print(f"compiling {cfg.algo_name} ({num_updates} updates of {learner.steps_per_update} env steps, "
          f"{num_chunks} chunks) ...", file=out, flush=True)
    with guard():
        chunk_fn(chunk)
    compile_s = time.perf_counter() - t0
    log = _Log(run_dir, members, start_chunk if resuming else None, cfg.tensorboard, sweep)
    episode_log = _EpisodeLog(run_dir, start_chunk if resuming else None, members)
    steps_total = num_updates * learner.steps_per_update
    bar = None
    if cfg.progress:
        from tqdm import tqdm
        bar = tqdm(total=steps_total, initial=min(start_chunk * chunk, num_updates) * learner.steps_per_update,
                   unit="step", unit_scale=True, dynamic_ncols=True, file=sys.stderr,
                   desc=f"{cfg.algo_name}/{cfg.env.preset}")

    evaluator = _Evaluator(cfg, env, params, module, acfg, num_chunks, members)
    best_agent = None                              # the policy state of best.jfc, once this process wrote it

    def checkpoint(c, wall):
        meta = {"chunk": c, "update": min(c * chunk, num_updates), "wall_s": wall, "best": best,
                "algo": cfg.algo_name, "env_steps": min(c * chunk, num_updates) * learner.steps_per_update}
        R.save_checkpoint(ckpt_dir / f"ckpt-{c:06d}.jfc", state, meta)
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
        metrics = jax.device_get(metrics)
        watchdog.end_chunk()
        dt = time.perf_counter() - t
        wall += dt
        row = {"chunk": c + 1, "update": c * chunk + n, "wall_s": round(wall, 3), "chunk_s": round(dt, 3),
               "steps_per_s": round(n * learner.steps_per_update / dt, 1)}
        row.update(_chunk_metrics(metrics))
        if sweep is not None:                      # losses, learning rate ... per configuration too
            row.update(sweep.metric_columns(metrics, skip=("episodes", "env_steps", *EPISODE_COLUMNS)))
        row["env_steps"] = (c * chunk + n) * learner.steps_per_update
        finite = np.asarray(finite_fn(state))
        if not finite.all():
            log.add(row)
            log.close()
            last = R.latest_checkpoint(run_dir)
            raise Diverged(
                f"non-finite parameters after chunk {c + 1} (seed index {np.flatnonzero(~finite).tolist()}): "
                f"the run stopped without saving them; its last good checkpoint is "
                f"{last.name if last else 'none'} and best.jfc is unchanged. Lower the learning rate or "
                f"clip gradients, and start a new run")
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
        if last or stop.requested or wall - saved_at >= cfg.checkpoint_every_s:
            checkpoint(c + 1, wall)
            saved_at = wall
        if stop.requested and not last:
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
    summary = _finish(cfg, env, acfg, evaluator, state, (best, best_agent), log, wall, compile_s, validation_s,
                      run_dir, num_chunks, ma, sweep)
    if sweep is not None:
        print(f"sweep: {sweep.num_configs} configurations x {sweep.num_seeds} seed(s), ranked by "
              f"{summary['sweep']['ranked_by']} (mean [95% interval over seeds]):", file=out)
        print(SW.markdown(summary["sweep"]["table"], sweep.fields), file=out)
    print(_one_line(summary), file=out)
    return summary


class _Evaluator:
    """Table II scores of every seed's deterministic policy, from one compiled function.

    It validates the chunks in :attr:`chunks` on the fixed validation set
    (``validation_scenarios``; those scores pick best.jfc) and scores the final
    policies on the development set (``eval_scenarios``).  The policy is built inside
    the compiled function from the runner state it is given
    (:func:`~jaxfrenet.evaluate.make_evaluator`), so every chunk reuses one
    compilation per scenario count.
    """

    FIELDS = ("speed", "safety", "comfort", "average", "success_rate", "mean_return")

    def __init__(self, cfg, env, params, module, acfg, num_chunks: int, num_members: int):
        from jaxfrenet.evaluate import make_evaluator
        # A sweep's members are scored as seeds: the policy does not depend on the swept values.
        self.env, self.params, self.num_seeds = env, params, num_members
        self.validating = int(cfg.validation_scenarios) > 0
        self.column = C.select_column(cfg)                 # e.g. val_average: what best.jfc maximises
        names = {"val_average": "average", "val_mean_return": "return", "val_success_rate": "success"}
        self.criterion = f"validation {names[self.column]}" if self.validating else "training success, then return"
        k = min(int(cfg.validations), num_chunks)
        self.chunks = {math.ceil(num_chunks * (i + 1) / k) for i in range(k)}
        self.num_validation = int(cfg.validation_scenarios)

        def make_act(agent):
            act = module.make_policy(agent, acfg, env, deterministic=True)
            return lambda s, obs, key: act(obs, key)

        self.scores = make_evaluator(env, params, make_act)
        self._sets = {}

    def _set(self, name: str, num: int):
        from jaxfrenet.evaluate import scenario_set
        if name not in self._sets:
            self._sets[name] = scenario_set(self.env, self.params, name, num)
        return self._sets[name]

    def per_seed(self, agent, name: str, num: int) -> list[dict]:
        """``summarise`` of each seed of a (policy) state with a leading seed axis."""
        from jaxfrenet.evaluate import summarise
        obs, state = self._set(name, num)
        return [summarise(self.scores(jax.tree.map(lambda x: x[i], agent), state, obs))
                for i in range(self.num_seeds)]

    def validate(self, state) -> dict:
        """A metrics row's ``val_*`` columns (means over seeds, and per seed)."""
        per_seed = self.per_seed(R.policy_state(state), "validation", self.num_validation)
        out = {}
        for k in self.FIELDS:
            vals = [s[k] for s in per_seed]
            out[f"val_{k}"] = float(np.mean(vals))
            out[f"val_{k}_per_seed"] = vals
        return out

    def blank(self) -> dict:
        nan = float("nan")
        return {c: v for k in self.FIELDS
                for c, v in ((f"val_{k}", nan), (f"val_{k}_per_seed", [nan] * self.num_seeds))}


def _finish(cfg, env, acfg, evaluator, state, best, log, wall, compile_s, validation_s, run_dir, num_chunks,
            training_ma=None, sweep=None):
    last = log.rows[-1] if log.rows else {}
    steps = int(float(last.get("env_steps", 0)))
    summary = {
        "algo": cfg.algo_name, "env_preset": cfg.env.preset, "action_mode": env.action_mode,
        "num_envs": getattr(acfg, "num_envs", None), "num_seeds": cfg.num_seeds, "env_steps": steps,
        "wall_s": round(wall, 2), "compile_s": round(compile_s, 2), "steps_per_s": round(steps / max(wall, 1e-9), 1),
        "final_training": {k: last.get(k) for k in ("episode_return", "episode_length", "success_rate")},
        "run_dir": str(run_dir),
    }
    if training_ma is not None:
        summary["training_ma100"] = training_ma
    if evaluator.validating:
        summary["validation_s"] = round(validation_s, 2)
    best_meta, best_agent = best
    if best_meta is not None:
        summary["best"] = {"chunk": best_meta["chunk"], "of_chunks": num_chunks,
                           "by": best_meta.get("by", evaluator.criterion), "score": best_meta["score"]}
    if cfg.eval_scenarios:
        n = int(cfg.eval_scenarios)
        # The development-set scores of the policy the run hands on (best.jfc, what
        # evaluate loads), and of the last one where that is another chunk.
        policies = [("evaluation", best_agent if best_agent is not None else R.policy_state(state),
                     best_meta["chunk"] if best_meta is not None else num_chunks)]
        if best_meta is not None and best_meta["chunk"] != num_chunks:
            policies.append(("evaluation_last", R.policy_state(state), num_chunks))
        for key, agent, at in policies:
            per_seed = evaluator.per_seed(agent, "development", n)
            mean = {k: float(np.mean([s[k] for s in per_seed])) for k in per_seed[0]}
            summary[key] = {"scenarios": n, "scenario_set": "development", "chunk": at,
                            **mean, "per_seed": per_seed}
    if sweep is not None:
        table = sweep.table(log.rows, evaluator.column if evaluator.validating else None, summary.get("evaluation"))
        summary["sweep"] = {
            "fields": C.sweep_fields(cfg), "configurations": sweep.num_configs, "members": sweep.num_members,
            "members_order": "configuration-major: member c * num_seeds + s is configuration c, seed s",
            "best_jfc": f"one chunk for every member: the best by {evaluator.criterion}, averaged over all "
                        f"{sweep.num_members} members",
            "ranked_by": sweep.ranked_by(table), "table": table}
    R.atomic_write(run_dir / "summary.json", json.dumps(summary, indent=1))
    title = f"{cfg.algo_name} on {cfg.env.preset} ({cfg.num_seeds} seed(s)"
    title += f" x {sweep.num_configs} configurations, band: lowest to highest seed)" if sweep else ")"
    log.plot(run_dir / "learning_curve.png", title)
    line = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "algo": cfg.algo_name, "env_preset": cfg.env.preset,
            "env_steps": steps, "wall_s": summary["wall_s"], "steps_per_s": summary["steps_per_s"],
            "success_rate": summary.get("evaluation", {}).get("success_rate",
                                                               summary["final_training"]["success_rate"]),
            "run_dir": str(run_dir)}
    with open(run_dir.parent / "runs.jsonl", "a") as f:
        f.write(json.dumps(line) + "\n")
    return summary


def _one_line(s: dict) -> str:
    ev = s.get("evaluation")
    best = s.get("best")
    which = f" of chunk {best['chunk']}/{best['of_chunks']} (best.jfc)" if best else ""
    tail = (f", development-set success{which} {ev['success_rate']:.1%} (Speed {ev['speed']:.0f} / Safety "
            f"{ev['safety']:.0f} / Comfort {ev['comfort']:.0f}, Average {ev['average']:.1f})" if ev else "")
    return (f"{s['algo']} on {s['env_preset']}: {s['env_steps']:,} env steps in {s['wall_s']:.0f} s "
            f"({s['steps_per_s']:,.0f} steps/s){tail} -> {s['run_dir']}")


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help", "help") for a in args):
        print(C.help_text())
        return 0
    if any(a.replace(" ", "") in ("distributed=true", "distributed=True") for a in args):
        # Before anything touches a JAX backend: one process per host, the same command everywhere.
        jax.distributed.initialize()
    try:
        cfg, resuming = resolve(args)
        summary = train(cfg, resuming)
    except C.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except R.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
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
