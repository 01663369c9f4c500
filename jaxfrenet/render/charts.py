"""Charts with their uncertainty: Table II as grouped bars, learning curves with a band over seeds.

* :func:`table_chart` -- a table of :func:`jaxfrenet.evaluate.table` (the JSON
  ``table-<set>.json`` that ``python -m jaxfrenet.evaluate`` writes): the four
  metrics as groups, one bar per agent with its 95 % interval, the paper's
  value of each re-built agent as a marker on that agent's bar, the legend
  outside the data;
* :func:`learning_chart` -- per learner, the mean over seeds of each chunk's
  validation score and training success rate against environment steps, with
  the 95 % t-interval of that mean as a band (:func:`learning_curves` reads
  them from the runs' ``metrics.csv``).

Both are 6.5 inches wide with text of at least 8 pt, like :mod:`.figures`.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from matplotlib.lines import Line2D

from jaxfrenet.evaluation import ROWS, TABLE_METRICS
from jaxfrenet.render.figures import AGENT_COLOURS, AGENT_NAMES, DPI, PAPER_COLUMNS
from jaxfrenet.render.frenet import FONT
from jaxfrenet.render.scene import _plt

__all__ = ["table_chart", "learning_curves", "learning_chart", "CURVE_METRICS", "t_quantile"]

# metrics.csv column: (axis label, scale to percent)
CURVE_METRICS = {"val_average": ("validation average score (%)", 1.0),
                 "success_rate": ("training success rate (%)", 100.0)}
# Student's t 97.5 % quantiles for 1..10 degrees of freedom.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def t_quantile(dof: int) -> float:
    """Student's t 97.5 % quantile: the table to 10 degrees of freedom, a Cornish-Fisher expansion above."""
    if dof <= len(_T975):
        return _T975[dof - 1]
    z = 1.959964
    return z + (z ** 3 + z) / (4 * dof) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * dof ** 2)


def _name(label: str, one_line: bool = True) -> str:
    name = AGENT_NAMES.get(label, label)
    return name.replace("\n", " ") if one_line else name


def _colour(label: str, i: int) -> str:
    """The agent's colour of :data:`~jaxfrenet.render.figures.AGENT_COLOURS`, else the next unused one."""
    spare = [f"C{k}" for k in range(10) if f"C{k}" not in AGENT_COLOURS.values()]
    return AGENT_COLOURS.get(label, spare[i % len(spare)])


def table_chart(t: dict, path=None, width: float = 6.5, paper: dict | None = None, title: str | None = None):
    """Grouped bars of Table II's four metrics with 95 % intervals; the paper's values as markers.

    ``paper``: ``{agent label: the paper's column}`` (default
    :data:`~jaxfrenet.render.figures.PAPER_COLUMNS`); an agent without a
    column has no marker.  Returns the figure (saved to ``path`` if given).
    """
    paper = PAPER_COLUMNS if paper is None else paper
    labels = list(t["agents"])
    fig = _plt().figure(figsize=(width, 3.0), dpi=DPI)
    ax = fig.add_axes((0.085, 0.13, 0.58, 0.72))
    n = max(len(labels), 1)
    bar_w = 0.8 / n
    x = np.arange(len(TABLE_METRICS))
    handles = []
    for i, label in enumerate(labels):
        rows = [t["agents"][label]["metrics"][k] for k in TABLE_METRICS]
        mean = np.array([r["mean"] for r in rows])
        low, high = np.array([r["ci95"][0] for r in rows]), np.array([r["ci95"][1] for r in rows])
        at = x - 0.4 + (i + 0.5) * bar_w
        bars = ax.bar(at, mean, bar_w * 0.92, color=_colour(label, i), yerr=np.stack([mean - low, high - mean]),
                      error_kw={"lw": 1.0, "capsize": 2.0, "capthick": 1.0}, gid=f"bars-{label}")
        seeds = rows[0]["n_seeds"]
        kind = t["agents"][label].get("kind", "")
        bars.set_label(_name(label, one_line=False) + (f", {seeds} seeds" if kind == "learned" else ""))
        handles.append(bars)
        column = t.get("paper", {}).get(paper.get(label, ""))
        if column:
            ax.plot(at, [column[k] for k in TABLE_METRICS], ls="none", marker="D", ms=4.5, mfc="white",
                    mec="black", mew=1.0, zorder=5, gid=f"paper-{label}")
    if any(t.get("paper", {}).get(paper.get(label, "")) for label in labels):
        handles.append(Line2D([], [], ls="none", marker="D", ms=4.5, mfc="white", mec="black", mew=1.0,
                              label="the paper's value\n(its Table II)"))
    ax.set_xticks(x)
    ax.set_xticklabels([title_ for _, title_, _ in ROWS[:len(TABLE_METRICS)]], fontsize=FONT + 1)
    ax.set_ylim(0, 100)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("score (%)", fontsize=FONT + 1)
    ax.tick_params(labelsize=FONT + 1, length=2)
    ax.grid(axis="y", alpha=0.3, lw=0.6)
    ax.set_axisbelow(True)
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(0.675, 0.49), fontsize=FONT, frameon=False,
               handlelength=1.2, labelspacing=0.55)
    kind = (f"{t['n_scenarios']} random scenarios" if t["scenario_set"] in ("test", "development", "validation")
            or t["scenario_set"].startswith("seed:") else "case study")
    fig.suptitle(title or f"Table II, {t['scenario_set']} set ({kind}): mean per-episode score, 95 % interval",
                 fontsize=FONT + 1, x=0.085, ha="left", y=0.975)
    if path is not None:
        fig.savefig(path, dpi=DPI)
    return fig


def learning_curves(runs: dict) -> dict:
    """``{label: {"env_steps": [...], "seeds": [...], metric: [[per seed]...]}}`` from run directories.

    ``runs``: ``{label: [run_dir, ...]}``, one seed per run directory (its
    config's ``seed``).  Each row of ``metrics.csv`` is a chunk of updates; a
    chunk without a validation has NaN there.  The seeds of a label must
    share their chunks' env-step counts (the same configuration).
    """
    from omegaconf import OmegaConf  # only the runs' config files need it
    out = {}
    for label, dirs in runs.items():
        steps, seeds, values = None, [], {m: [] for m in CURVE_METRICS}
        for d in dirs:
            d = Path(d)
            with open(d / "metrics.csv") as f:
                rows = list(csv.DictReader(f))
            these = [int(float(r["env_steps"])) for r in rows]
            if steps is None:
                steps = these
            elif these != steps:
                raise ValueError(f"{d}: its chunks end at other env steps than {dirs[0]}'s; one curve needs one grid")
            cfg = OmegaConf.load(d / "config.yaml")
            seeds.append(int(cfg.seed))
            for m in CURVE_METRICS:
                values[m].append([float(r[m]) if r.get(m, "") not in ("", None) else math.nan for r in rows])
        out[label] = {"env_steps": steps, "seeds": seeds, "run_dirs": [str(d) for d in dirs], **values}
    return out


def _band(rows: np.ndarray):
    """Mean over seeds and its 95 % t-interval, per column; columns with a NaN seed are NaN."""
    n = rows.shape[0]
    mean = rows.mean(axis=0)
    if n < 2:
        return mean, mean, mean
    half = t_quantile(n - 1) * rows.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half


def learning_chart(curves: dict, path=None, width: float = 6.5):
    """Per learner, the mean of each :data:`CURVE_METRICS` over seeds with its 95 % t-interval band.

    ``curves``: :func:`learning_curves`' dict.  Returns the figure (saved to
    ``path`` if given).
    """
    fig = _plt().figure(figsize=(width, 2.75), dpi=DPI)
    axes = [fig.add_axes((0.085 + i * 0.5, 0.16, 0.4, 0.56)) for i in range(len(CURVE_METRICS))]
    handles = []
    for i, (label, c) in enumerate(curves.items()):
        x = np.asarray(c["env_steps"], np.float64) / 1e6
        colour = _colour(label, i)
        for ax, (metric, (ylabel, scale)) in zip(axes, CURVE_METRICS.items()):
            rows = np.asarray(c[metric], np.float64) * scale
            keep = np.all(np.isfinite(rows), axis=0)           # the chunks every seed was measured at
            mean, low, high = _band(rows[:, keep])
            (line,) = ax.plot(x[keep], mean, color=colour, lw=1.5, marker="o", ms=2.5, gid=f"mean-{label}-{metric}")
            ax.fill_between(x[keep], low, high, color=colour, alpha=0.22, lw=0, gid=f"band-{label}-{metric}")
            ax.set_ylabel(ylabel, fontsize=FONT)
        line.set_label(f"{_name(label, one_line=False)}, {len(c['seeds'])} seeds")
        handles.append(line)
    for ax in axes:
        ax.set_xlabel("environment steps (millions)", fontsize=FONT)
        ax.tick_params(labelsize=FONT, length=2)
        ax.grid(alpha=0.3, lw=0.6)
        ax.set_xlim(left=0)
    fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.075, 0.985), ncol=len(handles),
               fontsize=FONT, frameon=False, handlelength=1.6, columnspacing=1.2)
    fig.text(0.085, 0.765, "mean over seeds per chunk of updates; band: 95 % t-interval of that mean",
             fontsize=FONT, ha="left")
    if path is not None:
        fig.savefig(path, dpi=DPI)
    return fig
