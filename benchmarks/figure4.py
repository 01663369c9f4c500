"""The paper's Figure 4: the 100-episode moving average (MA100) of the training return.

    python -m benchmarks.figure4 'ddpg=runs/ddpg-s*' 'trpo=runs/trpo-s*' [--out NAME]

Each ``LABEL=GLOB`` names one learner of the figure; the glob's run
directories (each may train several seeds, ``num_seeds``) are pooled under
the label, one curve per seed.  Measured: for every seed, the mean return of
the last 100 training episodes to end (:func:`jaxfrenet.training.runlog.episode_moving_average`
on ``episodes.npz``), placed at the environment-step count -- all envs of the
run together -- of the update in which the newest of them ended.  Plotted:
the mean over seeds, with a band of +- one standard deviation over seeds
(the sample standard deviation; no band for a single seed).

The paper's Fig. 4 shows the same statistic from its own CARLA logs (its
monitor.csv "MA100", one run per learner, in the reference setting).  Their
final and best values (``benchmarks.learning.PAPER_LOGS``) sit beside ours:
as dashed/dotted lines on the reference preset, whose reward scale is theirs,
and always as a table beside the plot.  On the paper preset an episode's
return is in the hundreds, so those lines would not be comparable.

On-policy learners (PPO, TRPO, A2C) end thousands of episodes in one update
(``num_envs * num_steps`` env steps) and in no recorded order, so their MA100
is, once an update ends 100 or more episodes, that update's mean return
(see ``episode_moving_average``); DQN and DDPG step every env once per update
(``num_envs`` env steps), so theirs is the paper's statistic itself.

Writes ``results/figures/figure4-<preset>.png`` and ``results/figure4-<preset>.json``
(per label: seeds, the env-step grid, mean and std on it, each seed's final and
best MA100).  ``--out NAME`` renames both; a NAME with a slash is a path for the
PNG, the JSON going beside it.  A run directory without ``summary.json`` is
still training and is skipped with a note.  Bad input exits 2 with one line
on stderr.
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
import math
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from benchmarks._common import RESULTS, machine, write
from benchmarks.learning import PAPER_LOGS
from jaxfrenet.config import ConfigError, upgrade_saved
from jaxfrenet.runs import CheckpointError
from jaxfrenet.training.runlog import MA_WINDOW, episode_moving_average

GRID_POINTS = 200
# Paper's names for the learners of its logs (its PPO is stable-baselines' PPO2).
PAPER_NAMES = {"ddpg": "DDPG", "trpo": "TRPO", "a2c": "A2C", "ppo": "PPO2"}


def parse_spec(spec: str) -> tuple[str, str]:
    label, sep, pattern = spec.partition("=")
    if not sep or not label or not pattern:
        raise ConfigError(f"expected LABEL=GLOB, got {spec!r}")
    return label, pattern


def load_config(run_dir: Path):
    path = run_dir / "config.yaml"
    if not path.exists():
        raise CheckpointError(f"{run_dir} is not a run directory: it has no config.yaml")
    try:
        return upgrade_saved(OmegaConf.load(path))
    except Exception as e:
        raise CheckpointError(f"{path} is not a readable run config ({str(e).splitlines()[0]})") from e


def steps_per_update(cfg) -> int:
    """Environment steps (all envs) per update, as the learners count them.

    DQN and DDPG step every env once per update (``num_envs``); the on-policy
    learners roll out ``num_steps`` steps of every env (``num_envs * num_steps``).
    A run-level ``num_envs`` (0: unset) overrides ``algo.num_envs``, as in
    :func:`jaxfrenet.config.algo_config`.
    """
    algo = cfg.algo
    num_envs = int(cfg.get("num_envs") or algo.num_envs)
    return num_envs * int(algo.num_steps) if "num_steps" in algo else num_envs


def update_env_steps(run_dir: Path, chunks: np.ndarray, spu: int) -> np.ndarray:
    """The env-step count at the end of the update each ``episodes.npz`` row is (``chunks``: its chunk column).

    metrics.csv gives each chunk's last update; a chunk's rows are its updates
    in order, so row k of a chunk with n rows is update ``last - n + 1 + k``.
    """
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    last_update = {int(r["chunk"]): int(r["update"]) for r in rows}
    for r in rows:        # the config and the log must agree on the steps an update takes
        if int(float(r["env_steps"])) != int(r["update"]) * spu:
            raise CheckpointError(f"{run_dir}: metrics.csv has {r['env_steps']} env steps after update "
                                  f"{r['update']}, not {spu} per update as its config.yaml says")
    updates = np.empty(chunks.shape, np.int64)
    for c in np.unique(chunks):
        if int(c) not in last_update:
            raise CheckpointError(f"{run_dir}: episodes.npz has chunk {c}, which metrics.csv lacks")
        at = np.flatnonzero(chunks == c)
        updates[at] = last_update[int(c)] - len(at) + 1 + np.arange(len(at))
    return updates * spu


def load_run(run_dir: Path) -> dict:
    """One finished run directory's MA100 curves (one per seed) against env steps."""
    cfg = load_config(run_dir)
    path = run_dir / "episodes.npz"
    if not path.exists():
        raise CheckpointError(f"{run_dir} has no episodes.npz (trained before the episode log existed?)")
    with np.load(path) as z:
        chunks, episodes, return_sum = z["chunk"], z["episodes"], z["return_sum"]
    num_seeds = int(cfg.num_seeds)
    if episodes.ndim != 2 or episodes.shape[1] != num_seeds:
        raise CheckpointError(f"{path}: episodes has shape {episodes.shape}, not (updates, {num_seeds} seeds)")
    if not len(chunks):
        raise CheckpointError(f"{path} holds no updates")
    spu = steps_per_update(cfg)
    steps = update_env_steps(run_dir, chunks, spu)
    if int(chunks.min()) != 1:
        print(f"note: {run_dir}: episodes.npz starts at chunk {int(chunks.min())} (resumed from a run "
              "without it): its MA100 starts there")
    summary = json.loads((run_dir / "summary.json").read_text())
    seeds = []
    for i in range(num_seeds):
        ma, ended = episode_moving_average(episodes[:, i], return_sum[:, i])
        ok = np.isfinite(ma)
        if not ok.any():
            raise CheckpointError(f"{run_dir}: seed {int(cfg.seed) + i} ended fewer than {MA_WINDOW} "
                                  "training episodes: no MA100")
        seeds.append({"run_dir": str(run_dir), "seed": int(cfg.seed) + i, "env_steps": steps[ok],
                      "ma100": ma[ok], "episodes": int(ended[-1])})
        logged = (summary.get("training_ma100") or {}).get("final")
        if logged and abs(logged[i] - ma[-1]) > 1e-6 * max(1.0, abs(ma[-1])):
            print(f"note: {run_dir} seed {int(cfg.seed) + i}: final MA100 {ma[-1]:.3f} here, "
                  f"{logged[i]:.3f} in summary.json")
    return {"run_dir": str(run_dir), "algo": str(cfg.algo_name), "preset": str(cfg.env.preset),
            "steps_per_update": spu, "seeds": seeds}


def collect(label: str, pattern: str) -> dict | None:
    """The label's pooled seeds (None, with a note, when all its runs are still training)."""
    dirs = [Path(p) for p in sorted(glob.glob(str(Path(pattern).expanduser()))) if Path(p).is_dir()]
    if not dirs:
        raise ConfigError(f"{label}={pattern}: the glob matches no directory")
    runs = []
    for d in dirs:
        load_config(d)                                  # every match must be a run directory
        if not (d / "summary.json").exists():
            print(f"note: skipping {d}: still training (no summary.json)")
            continue
        runs.append(load_run(d))
    if not runs:
        print(f"note: skipping {label}: none of its {len(dirs)} run directories has finished")
        return None
    seeds = [s for r in runs for s in r["seeds"]]
    ids = [s["seed"] for s in seeds]
    if len(set(ids)) < len(ids):
        print(f"note: {label} pools runs that share a seed number ({sorted(ids)}): "
              "they count as separate seeds")
    # Each seed's curve is interpolated (linearly, in env steps) onto one grid
    # before the mean and std are taken: the seeds' updates need not end at the
    # same env steps (other num_envs, other totals), and a mean needs one x.  The
    # grid spans the steps every seed covers: from the latest first MA100 (100
    # episodes must end first) to the shortest run's end.
    start = max(float(s["env_steps"][0]) for s in seeds)
    end = min(float(s["env_steps"][-1]) for s in seeds)
    grid = np.linspace(start, end, GRID_POINTS) if end > start else np.asarray([end])
    curves = np.stack([np.interp(grid, s["env_steps"], s["ma100"]) for s in seeds])
    mean = curves.mean(axis=0)
    std = curves.std(axis=0, ddof=1) if len(seeds) > 1 else None
    algos = sorted({r["algo"] for r in runs})
    return {"label": label, "glob": pattern, "algo": algos[0] if len(algos) == 1 else "+".join(algos),
            "preset": runs[0]["preset"], "presets": {r["preset"] for r in runs},
            "run_dirs": [r["run_dir"] for r in runs], "steps_per_update": sorted({r["steps_per_update"] for r in runs}),
            "n_seeds": len(seeds), "grid": grid, "mean": mean, "std": std, "seeds": seeds}


def _finite(x):
    """A float for JSON: NaN and inf become null."""
    return float(x) if x is not None and math.isfinite(x) else None


def paper_table() -> str:
    """The paper logs' final and best MA100 per learner, with their notes as footnotes."""
    rows, notes = [f"{'':6s}{'final':>6s}{'best':>7s}"], []
    for algo, log in PAPER_LOGS.items():
        name = PAPER_NAMES.get(algo, algo)
        if log.get("note") and log["note"] != name:
            notes.append(f"{'*' * (len(notes) + 1)} {log['note']}")
            name += "*" * len(notes)
        rows.append(f"{name:6s}{log['final_ma100']:6.1f}{log['best_ma100']:7.1f}")
    return "\n".join(rows + notes)


def plot(labels: list[dict], preset: str, path: Path):
    from matplotlib.figure import Figure  # no pyplot: no backend or global state needed
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(7.5, 3.8), dpi=130)
    # The data on the left, the legend and the paper's numbers in a column on the right.
    ax = fig.add_axes((0.095, 0.13, 0.565, 0.75))
    colors = [f"C{i}" for i in range(10)]
    handles = []
    on_reference = preset == "reference"
    for i, lab in enumerate(labels):
        color = colors[i % len(colors)]
        x = lab["grid"] / 1e6
        (line,) = ax.plot(x, lab["mean"], color=color, lw=1.6)
        if lab["std"] is not None:
            ax.fill_between(x, lab["mean"] - lab["std"], lab["mean"] + lab["std"], color=color, alpha=0.22, lw=0)
        line.set_label(f"{lab['label']} ({lab['algo']}, {lab['n_seeds']} seed{'s' * (lab['n_seeds'] > 1)})")
        handles.append(line)
        paper = PAPER_LOGS.get(lab["algo"])
        if on_reference and paper:             # the paper's scale is the reference preset's
            ax.axhline(paper["final_ma100"], color=color, ls="--", lw=0.9, alpha=0.9)
            ax.axhline(paper["best_ma100"], color=color, ls=":", lw=0.9, alpha=0.9)
    if on_reference and any(PAPER_LOGS.get(lab["algo"]) for lab in labels):
        handles += [Line2D([], [], color="0.35", ls="--", lw=0.9, label="paper's final MA100"),
                    Line2D([], [], color="0.35", ls=":", lw=0.9, label="paper's best MA100")]
    ax.set_xlabel("environment steps (millions, all envs)", fontsize=9)
    ax.set_ylabel(f"MA{MA_WINDOW} episode return\n(sum of rewards per episode)", fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.3)
    ax.set_xlim(left=0)
    seeds = "seeds per learner: " + ", ".join(f"{lab['label']} {lab['n_seeds']}" for lab in labels)
    title = [f"Fig. 4 on the {preset} preset: MA{MA_WINDOW} of training returns, mean \u00b1 std over seeds",
             *textwrap.wrap(seeds, 100)]
    fig.suptitle("\n".join(title), fontsize=9.5, x=0.5, y=0.985, va="top")
    fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.675, 0.885), fontsize=8,
               frameon=False, title="band: \u00b1 1 std over seeds", title_fontsize=8, alignment="left")
    scale = "" if on_reference else "\n(another reward scale than\nthis preset's: not comparable)"
    fig.text(0.685, 0.13, f"Paper's CARLA logs, reference\nsetting, 1 run each: MA{MA_WINDOW}{scale}\n\n"
             + paper_table(), fontsize=8, family="monospace", va="bottom", ha="left")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("specs", nargs="+", metavar="LABEL=GLOB",
                    help="a learner's label and a glob of its run directories (quote the glob)")
    ap.add_argument("--out", default=None,
                    help="output name (default figure4-<preset>); with a slash, the PNG's path")
    args = ap.parse_args(argv)
    try:
        specs = [parse_spec(s) for s in args.specs]
        names = [label for label, _ in specs]
        if len(set(names)) < len(names):
            raise ConfigError(f"a label is given twice: {names}")
        labels = [lab for lab in (collect(label, pattern) for label, pattern in specs) if lab is not None]
        if not labels:
            raise ConfigError("no finished run to plot")
        presets = sorted(set().union(*(lab["presets"] for lab in labels)))
        if len(presets) > 1:
            which = "; ".join(f"{lab['label']}: {', '.join(sorted(lab['presets']))}" for lab in labels)
            raise ConfigError(f"the runs are of different presets ({which}): one figure per preset")
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    preset = presets[0]

    name = args.out or f"figure4-{preset}"
    if "/" in name:
        png = Path(name) if Path(name).suffix else Path(name).with_suffix(".png")
    else:
        png = RESULTS / "figures" / f"{name.removesuffix('.png')}.png"
    plot(labels, preset, png)

    rows = {}
    for lab in labels:
        per_seed = [{"run_dir": s["run_dir"], "seed": s["seed"], "episodes": s["episodes"],
                     "env_steps": int(s["env_steps"][-1]), "final_ma100": _finite(s["ma100"][-1]),
                     "best_ma100": _finite(np.max(s["ma100"])),
                     "best_at_env_steps": int(s["env_steps"][np.argmax(s["ma100"])])} for s in lab["seeds"]]
        rows[lab["label"]] = {
            "algo": lab["algo"], "glob": lab["glob"], "run_dirs": lab["run_dirs"],
            "steps_per_update": lab["steps_per_update"], "n_seeds": lab["n_seeds"],
            "env_steps": [int(round(x)) for x in lab["grid"]],
            "mean": [round(float(x), 4) for x in lab["mean"]],
            "std": None if lab["std"] is None else [round(float(x), 4) for x in lab["std"]],
            "seeds": per_seed}
        finals = [s["final_ma100"] for s in per_seed]
        bests = [s["best_ma100"] for s in per_seed]
        spread = lambda v: f" \u00b1 {np.std(v, ddof=1):.1f}" if len(v) > 1 else ""
        print(f"{lab['label']:>12s} ({lab['algo']}, {lab['n_seeds']} seed(s), to {int(lab['grid'][-1]):,} env steps): "
              f"final MA{MA_WINDOW} {np.mean(finals):.1f}{spread(finals)}, best {np.mean(bests):.1f}{spread(bests)}")
    payload = {"preset": preset, "window": MA_WINDOW, "grid_points": GRID_POINTS, "std": "sample (ddof=1) over seeds",
               "figure": str(png), "labels": rows,
               "paper_logs": {"what": "the paper's CARLA training logs, reference setting, one run per learner",
                              **PAPER_LOGS}}
    if "/" in name:
        path = png.with_suffix(".json")
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"machine": machine(), "unix_time": time.time(), **payload}, indent=1))
        tmp.replace(path)
    else:
        path = write(name.removesuffix(".png"), payload)
    print(f"wrote {png}\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
