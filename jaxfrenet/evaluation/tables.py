"""The paper's tables from score matrices: means with 95 % intervals, paired comparisons, the
agent that leads each metric, and their Markdown, CSV and bar-chart forms.

:func:`score_matrices` scores every :class:`Agent` on the same scenarios (every
seed of a trained run) as ``[seeds, scenarios]`` matrices; :func:`table` turns
them into means with intervals and paired differences (:mod:`jaxfrenet.stats`).
"""
from __future__ import annotations

import csv
import dataclasses
import itertools
from collections.abc import Callable

import jax
import numpy as np

from jaxfrenet import stats as S
from jaxfrenet.env.scenarios import case_study_state
from jaxfrenet.evaluation.rollout import EVAL_SEED, scenario_set

__all__ = ["PAPER_TABLE", "ROWS", "TABLE_METRICS", "CASES", "Agent", "initial_states", "score_matrices", "table",
           "markdown_table", "write_csv", "bar_chart", "means"]

# The paper's Table II (1000 random scenarios) and Table I (case studies 1-3).
PAPER_TABLE = {
    "test": {"Safe Baseline": {"speed": 55, "safety": 58, "comfort": 81, "average": 65},
             "Agile Baseline": {"speed": 81, "safety": 28, "comfort": 47, "average": 52},
             "Discrete RL": {"speed": 74, "safety": 41, "comfort": 70, "average": 62},
             "End-to-end RL": {"speed": 76, "safety": 52, "comfort": 78, "average": 69}},
}
for _i, _case in enumerate(("case1", "case2", "case3")):
    _t = {"Safe Baseline": ((76, 70, 63), (60, 65, 64), (90, 97, 94)),
          "Agile Baseline": ((80, 70, 63), (33, 61, 23), (80, 93, 78)),
          "Discrete RL": ((93, 72, 72), (48, 62, 25), (72, 98, 78)),
          "End-to-end RL": ((94, 87, 71), (54, 36, 27), (76, 82, 80))}
    PAPER_TABLE[_case] = {a: {"speed": v[0][_i], "safety": v[1][_i], "comfort": v[2][_i],
                              "average": round(sum(x[_i] for x in v) / 3)} for a, v in _t.items()}
# (key in the score matrices, row title, decimals); the first four are Table II's metrics,
# which carry the bold mark; success and collision are in percent.
ROWS = (("speed", "Speed", 1), ("safety", "Safety", 1), ("comfort", "Comfort", 1), ("average", "Average", 1),
        ("success", "Success %", 1), ("collision", "Collision %", 1), ("episode_return", "Return", 0))
TABLE_METRICS = tuple(k for k, _, _ in ROWS[:4])
# The case studies (Table I): one scenario each.
CASES = ("case1", "case2", "case3")


@dataclasses.dataclass
class Agent:
    """An agent of a table: how to score it on a batch of scenarios, and what it is.

    ``score(state, obs, key, params=None) -> [per-seed scores]``: one dict of
    per-episode arrays ``[B]`` (:func:`evaluate_policy`) per trained seed, one
    for a baseline.  ``params`` (default :attr:`params`) are the env params of
    the rollout, traced: a sweep over them does not recompile.  A baseline
    plans with the params it was built with (its speed limits and target).
    """

    label: str
    kind: str                         # "baseline", "random" or "learned"
    env: object
    params: object
    score: Callable
    runs: tuple = ()
    policy: Callable | None = None    # seed 0's policy(state, obs, key), for the case-study figure
    command: str = ""                 # the training command of a learned agent, from today's defaults
    perception: str = ""              # a baseline's: exact or sensor


def initial_states(name: str, agent: Agent, num: int, params=None):
    """``(obs, state)`` of a scenario set (or a case study) in ``agent``'s environment (``params``:
    other env params than the agent's)."""
    params = agent.params if params is None else params
    if name in CASES:
        return case_study_state(agent.env, name, 1, params)
    return scenario_set(agent.env, params, name, num)


def score_matrices(agents: list[Agent], name: str, num: int, seed: int = EVAL_SEED,
                   env_overrides: dict | None = None) -> dict:
    """``{label: {row key: [seeds, scenarios] float64}}`` on one scenario set (success and collision in %).

    ``env_overrides`` changes EnvParams fields for this call only (traced: no
    recompilation), e.g. ``{"density_min": 0.3, "density_max": 0.3}``.
    """
    out = {}
    for agent in agents:
        params = agent.params.replace(**env_overrides) if env_overrides else None
        obs, state = initial_states(name, agent, num, params)
        per_seed = agent.score(state, obs, jax.random.key(seed), params)
        out[agent.label] = {
            k: np.stack([np.asarray(s[k], np.float64) * (100.0 if k in ("success", "collision") else 1.0)
                         for s in per_seed]) for k, _, _ in ROWS}
    return out


def table(name: str, matrices: dict, kinds: dict | None = None, resamples: int = S.NUM_RESAMPLES,
          extra: dict | None = None) -> dict:
    """Table II of one scenario set as data: per agent and row the mean, ``ci95``, seeds and per-seed means;
    every pair of agents' paired difference on the four metrics; and which agent leads each.

    A lead (``best[metric]``) is the agent of the largest mean whose paired
    interval against every other agent excludes zero; ``None`` when it ties
    with one (see :mod:`jaxfrenet.stats`).
    """
    labels = list(matrices)
    agents = {}
    for label in labels:
        rows = {}
        for i, (k, _, _) in enumerate(ROWS):
            iv = S.interval(matrices[label][k], num_resamples=resamples, seed=i)
            rows[k] = {"mean": iv.mean, "ci95": [iv.low, iv.high], "n_seeds": iv.n_seeds,
                       "n_scenarios": iv.n_scenarios, "per_seed": list(iv.per_seed)}
        agents[label] = {"kind": (kinds or {}).get(label, ""), "metrics": rows}
    comparisons, best = {}, {}
    for i, k in enumerate(TABLE_METRICS):
        comparisons[k] = []
        for a, b in itertools.combinations(labels, 2):
            d = S.paired_difference(matrices[a][k], matrices[b][k], num_resamples=resamples, seed=100 + i)
            comparisons[k].append({"a": a, "b": b, "difference": d.mean, "ci95": [d.low, d.high]})
        top = max(labels, key=lambda a: agents[a]["metrics"][k]["mean"]) if labels else None
        leads = all(c["ci95"][0] > 0 if c["a"] == top else c["ci95"][1] < 0
                    for c in comparisons[k] if top in (c["a"], c["b"]))
        best[k] = top if leads and len(labels) > 1 else None
    n = next(iter(matrices.values()))["speed"].shape[1] if matrices else 0
    return {"scenario_set": name, "n_scenarios": n, "confidence": S.CONFIDENCE, "resamples": resamples,
            **(extra or {}), "agents": agents, "comparisons": comparisons, "best": best,
            "paper": PAPER_TABLE[name if name in CASES else "test"]}      # any random set lies beside Table II


def _cell(row: dict, decimals: int) -> str:
    m, (lo, hi) = row["mean"], row["ci95"]
    if row["n_scenarios"] == 1 and row["n_seeds"] == 1:
        return f"{m:.{decimals}f}"
    return f"{m:.{decimals}f} [{lo:.{decimals}f}, {hi:.{decimals}f}]"


def markdown_table(t: dict) -> str:
    """The paper's layout: a row per metric, a column per agent with its 95 % interval, then the paper's."""
    name, labels, paper = t["scenario_set"], list(t["agents"]), t["paper"]
    head = ["", *labels] + [f"paper {a}" for a in paper]
    kind = f"{t['n_scenarios']} random scenarios" if name not in CASES else "case study"
    lines = [f"**{name}** ({kind}; mean [95 % interval])", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for k, title, dec in ROWS:
        cells = [_cell(t["agents"][a]["metrics"][k], dec) for a in labels]
        if k in t["best"] and t["best"][k] is not None:
            cells = [f"**{c}**" if a == t["best"][k] else c for a, c in zip(labels, cells)]
        cells += [str(paper[a][k]) if k in paper[a] else "" for a in paper]
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    seeds = ", ".join(f"{a} {t['agents'][a]['metrics']['speed']['n_seeds']}" for a in labels
                      if t["agents"][a]["kind"] == "learned")
    lines += ["", "Bold marks a lead whose paired 95 % interval excludes zero against every other agent."
              + (f" Seeds: {seeds}." if seeds else "")]
    ties = []
    for k, title, _ in ROWS[:4]:
        if t["best"].get(k) is None and len(labels) > 1:
            top = max(labels, key=lambda a: t["agents"][a]["metrics"][k]["mean"])
            tied = [c for c in t["comparisons"][k] if top in (c["a"], c["b"]) and c["ci95"][0] <= 0 <= c["ci95"][1]]
            ties.append(f"{title}: {top} ties with " + ", ".join(
                f"{c['b'] if c['a'] == top else c['a']} ({_signed(c, top)})" for c in tied))
    if ties:
        lines.append("No lead (difference to the top agent, [95 % interval]): " + "; ".join(ties) + ".")
    return "\n".join(lines)


def _signed(c: dict, top: str) -> str:
    """The comparison as top minus the other."""
    sign = 1.0 if c["a"] == top else -1.0
    lo, hi = sorted((sign * c["ci95"][0], sign * c["ci95"][1]))
    return f"{sign * c['difference']:+.1f} [{lo:+.1f}, {hi:+.1f}]"


def write_csv(t: dict, path):
    """The table as CSV: a row per metric, each agent's mean and 95 % interval, then the paper's values."""
    labels, paper = list(t["agents"]), t["paper"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["metric"] + [f"{a} {c}" for a in labels for c in ("mean", "ci95_low", "ci95_high")]
                   + [f"paper: {a}" for a in paper])
        for k, title, _ in ROWS:
            cells = []
            for a in labels:
                r = t["agents"][a]["metrics"][k]
                cells += [f"{r['mean']:.3f}", f"{r['ci95'][0]:.3f}", f"{r['ci95'][1]:.3f}"]
            w.writerow([title] + cells + [paper[a].get(k, "") for a in paper])


def bar_chart(t: dict, path):
    """Grouped bars of the four metrics with their 95 % intervals, the paper's values as markers."""
    # Imported when a chart is drawn: matplotlib is slow to import, and the Figure class, not
    # pyplot, leaves a notebook's backend alone.
    from matplotlib.figure import Figure
    labels, paper = list(t["agents"]), t["paper"]
    fig = Figure(figsize=(8.0, 3.4))
    ax = fig.subplots()
    width = 0.8 / max(len(labels), 1)
    x = np.arange(len(TABLE_METRICS))
    for i, label in enumerate(labels):
        rows = [t["agents"][label]["metrics"][k] for k in TABLE_METRICS]
        mean = np.array([r["mean"] for r in rows])
        err = np.abs(np.array([[r["ci95"][0] for r in rows], [r["ci95"][1] for r in rows]]) - mean)
        ax.bar(x + i * width, mean, width, yerr=err, capsize=2, label=label, error_kw={"lw": 0.8})
    centre = x + 0.4 - width / 2
    for j, (name, vals) in enumerate(paper.items()):
        ax.plot(centre + (j - (len(paper) - 1) / 2) * 0.12, [vals[k] for k in TABLE_METRICS],
                linestyle="none", marker="ovsD"[j % 4], markersize=5, markeredgecolor="black",
                markerfacecolor="white", label=f"paper {name}")
    ax.set_xticks(centre)
    ax.set_xticklabels([title for _, title, _ in ROWS[:4]], fontsize=9)
    ax.set_ylim(0, 100)
    ax.set_ylabel("score (%)", fontsize=9)
    ax.set_title(f"{t['scenario_set']}: mean per-episode scores, 95 % intervals", fontsize=10)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def means(t: dict) -> dict:
    """``{agent: {row key: mean}}`` of a table (``success`` and ``collision`` in %)."""
    return {a: {k: r["mean"] for k, r in v["metrics"].items()} for a, v in t["agents"].items()}
