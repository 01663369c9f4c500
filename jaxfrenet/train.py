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
uninterrupted one.  Ctrl-C writes a checkpoint after the chunk in flight and
exits (status 130).  Bad input exits with status 2 and one line on stderr.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import signal
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np
from omegaconf import OmegaConf

try:                                     # optional: pip install "jaxfrenet[tensorboard]"
    from tensorboardX import SummaryWriter
except ImportError:
    SummaryWriter = None

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet import sweep as SW

__all__ = ["main", "train", "episode_moving_average"]

# Keys that may change when resuming (they do not change what is computed).
RESUMABLE_OVERRIDES = ("progress", "tensorboard", "eval_scenarios", "resume")
STEPS_PER_CHUNK = 100_000
# The paper's logs judge a run by the moving average of its training episodes'
# returns over 100 episodes (their monitor.csv "MA100").
MA_WINDOW = 100


class _Interrupt:
    """Turns SIGINT into a flag checked between chunks (a second one aborts at once)."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.requested:
            signal.signal(signal.SIGINT, self._previous)
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._previous)
        return False


def resolve(args: list[str]):
    """``(cfg, resuming)`` for command-line arguments (``resume=<dir>`` reloads that run's config)."""
    overrides = dict(a.split("=", 1) for a in args if "=" in a)
    resume = overrides.get("resume", "")
    if not resume:
        cfg = C.parse(args)
        if not cfg.run_dir:
            cfg.run_dir = f"runs/{cfg.algo_name}-{cfg.env.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
        return cfg, False
    bad = [k for k in overrides if k not in RESUMABLE_OVERRIDES]
    if bad:
        raise C.ConfigError(f"resume continues a run with its own config; {bad[0]!r} cannot change "
                            f"(allowed with resume: {', '.join(k for k in RESUMABLE_OVERRIDES if k != 'resume')})")
    path = Path(resume) / "config.yaml"
    if not path.exists():
        raise C.ConfigError(f"cannot resume {resume!r}: {path} does not exist (not a run directory)")
    try:
        saved = OmegaConf.load(path)
    except Exception as e:
        raise C.ConfigError(f"cannot resume {resume!r}: {path} is not valid YAML ({e})") from e
    cfg = C.from_saved(saved, [f"{k}={v}" for k, v in overrides.items() if k != "resume"])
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
            if SummaryWriter is None:
                print("tensorboard=true, but tensorboardX is not installed: no events are written "
                      "(pip install 'jaxfrenet[tensorboard]', or tensorboard=false)", file=sys.stderr)
            else:
                # A resume opens a new events file that purges every step the earlier files logged
                # (events still in flight when a run was killed may be lost) and logs metrics.csv's
                # kept rows again: after any resume the events hold each row once, as metrics.csv.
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
                ax.set_xlabel("environment steps")
                ax.set_ylabel(label)
                ax.grid(alpha=0.3)
                continue
            seeds = [k for k in self.fields if k.startswith(key + "_seed")]
            for k in seeds:
                ax.plot(steps, [float(r[k] or "nan") for r in self.rows], lw=0.8, alpha=0.5)
            ax.plot(steps, [float(r[key] or "nan") for r in self.rows], lw=2.0, color="k",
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
        def value(row, k):                                # rows hold floats, or strings read back from the csv
            v = row.get(k)
            return float("nan") if v is None or v == "" else float(v)

        n = self.sweep.num_seeds
        for c in range(self.sweep.num_configs):
            mean = [value(r, SW.config_column(key, c)) for r in self.rows]
            line, = ax.plot(steps, mean, lw=1.6, label=self.sweep.describe(c))
            if n > 1:
                seeds = np.asarray([[value(r, k) for k in SW.member_columns(key, c, n)] for r in self.rows])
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
    with _Interrupt() as stop:
        return _train(cfg, resuming, out, stop)


def _train(cfg, resuming, out, stop) -> dict:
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
    else:
        if (run_dir / "config.yaml").exists() and R.latest_checkpoint(run_dir) is not None:
            raise C.ConfigError(f"run_dir {str(run_dir)!r} already holds a run; resume it with resume={run_dir} "
                                "or choose another run_dir")
        with guard():
            state = init(keys)
        run_dir.mkdir(parents=True, exist_ok=True)
        R.atomic_write(run_dir / "config.yaml", OmegaConf.to_yaml(cfg))

    def run_chunk(state, n):
        return jax.lax.scan(lambda s, _: update_all(s), state, None, length=n)

    t0 = time.perf_counter()
    compiled = {}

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
        state, metrics = chunk_fn(n)(state)
        metrics = jax.device_get(metrics)
        dt = time.perf_counter() - t
        wall += dt
        row = {"chunk": c + 1, "update": c * chunk + n, "wall_s": round(wall, 3), "chunk_s": round(dt, 3),
               "steps_per_s": round(n * learner.steps_per_update / dt, 1)}
        row.update(_chunk_metrics(metrics))
        if sweep is not None:                      # losses, learning rate ... per configuration too
            row.update(sweep.metric_columns(metrics, skip=("episodes", "env_steps", *EPISODE_COLUMNS)))
        row["env_steps"] = (c * chunk + n) * learner.steps_per_update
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
        return {"interrupted": True}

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
    return 130 if summary.get("interrupted") else 0


if __name__ == "__main__":
    sys.exit(main())
