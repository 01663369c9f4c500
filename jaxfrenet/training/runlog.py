"""The run's log: ``metrics.csv`` and TensorBoard (:class:`MetricsLog`), ``episodes.npz``
(:class:`EpisodeLog`) and the learning curve.

A chunk's metrics (per update and seed) become one row of ``metrics.csv``
(:func:`chunk_metrics`: means over updates and seeds, the episode statistics
weighted by the episodes that ended; with several seeds, a column per seed too).
Both logs are rewound to the checkpoint on resume, so a resumed run's logs equal
an uninterrupted run's.
"""
from __future__ import annotations

import csv
import importlib.util
import io
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from jaxfrenet import runs as R
from jaxfrenet import sweep as SW

__all__ = ["MA_WINDOW", "EPISODE_COLUMNS", "HAS_TENSORBOARD", "chunk_metrics", "episode_moving_average",
           "EpisodeLog", "MetricsLog"]

# TensorBoard is optional (pip install "jaxfrenet[tensorboard]"), and tensorboardX imports torch
# where it is installed, which takes seconds: it is imported only by a run that writes events.
HAS_TENSORBOARD = importlib.util.find_spec("tensorboardX") is not None

# The paper's logs judge a run by the moving average of its training episodes'
# returns over 100 episodes (their monitor.csv "MA100").
MA_WINDOW = 100

# The episode statistics of a chunk's metrics, weighted by the episodes that ended.
EPISODE_COLUMNS = ("episode_return", "episode_length", "success_rate")


def chunk_metrics(metrics: dict) -> dict:
    """Means over a chunk's updates and seeds (episode statistics weighted by episodes; counts summed)."""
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
        elif k == "invalid_actions":      # a count: the chunk's total, per seed, then the seeds' mean
            out[k] = float(v.sum(axis=0).mean())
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


class EpisodeLog:
    """``episodes.npz``: per update and seed, the training episodes that ended and their return sum.

    Rewound to the checkpoint on resume, like metrics.csv.  It lets a run be
    judged as the paper's logs judge theirs, by the MA100 of its training
    episodes (``summary.json``'s ``training_ma100``).  That needs the
    episodes' order, which an update keeps only where it is one step of every
    env (DQN, DDPG): an on-policy update ends thousands of episodes at once.
    """

    def __init__(self, run_dir: Path, resume_chunk: int | None, num_seeds: int, write: bool = True):
        self.path, self.write = run_dir / "episodes.npz", write      # write: False on processes other than 0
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
        if not self.write:
            return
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


class MetricsLog:
    """metrics.csv (rewound to the checkpoint on resume), TensorBoard, the learning curve.

    With ``write=False`` (processes other than 0 of a multi-host run) it keeps the rows and writes nothing.
    """

    def __init__(self, run_dir: Path, num_seeds: int, resume_chunk: int | None, tensorboard: bool, sweep=None,
                 write: bool = True):
        self.path, self.write = run_dir / "metrics.csv", write
        self.num_seeds = num_seeds
        self.sweep = sweep                 # a sweep's per-member lists become per-configuration columns
        self.rows: list[dict] = []
        if resume_chunk is not None and self.path.exists():
            with open(self.path) as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["chunk"]) <= resume_chunk]
        self.fields: list[str] | None = list(self.rows[0].keys()) if self.rows else None
        self._rewrite()
        self.tb = None
        if tensorboard and write:
            if not HAS_TENSORBOARD:
                print("tensorboard=true, but tensorboardX is not installed: no events are written "
                      "(pip install 'jaxfrenet[tensorboard]', or tensorboard=false)", file=sys.stderr)
            else:
                # A resume opens a new events file that purges every step the earlier files logged
                # (events still in flight when a run was killed may be lost) and logs metrics.csv's
                # kept rows again: after any resume the events hold each row once, as metrics.csv.
                from tensorboardX import SummaryWriter  # optional and slow to import (see HAS_TENSORBOARD)
                self.tb = SummaryWriter(str(run_dir), purge_step=0 if resume_chunk is not None else None)
                for row in self.rows:
                    self._log_scalars(row)

    def _rewrite(self):
        if self.fields is None or not self.write:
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
            # Imported when the curve is drawn, at the end of a run: matplotlib is slow to import, and
            # the Figure class, not pyplot, leaves a notebook's backend alone.
            from matplotlib.figure import Figure
        except ImportError:
            return None
        if not self.rows or not self.write:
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
