"""The paper's claims, one by one: which orderings of its Table II and Table I jaxfrenet confirms.

    python -m benchmarks.claims                   # reads benchmarks/results/evaluation/scores-*.npz
    python -m benchmarks.claims --scores DIR --set development

Each claim is an ordering the paper reports (Table II, its 1000 random
scenarios; Table I and the text, its three case studies), written as pairwise
comparisons "x > y" of one metric.  Every comparison is a paired difference
on the same scenarios with its 95 % interval (:func:`jaxfrenet.stats.
paired_difference`, over seeds and scenarios).  A claim is

* **confirmed** when every one of its comparisons has an interval above zero;
* **contradicted** when at least one has an interval below zero (the reverse
  ordering holds);
* **not resolved** otherwise (a tie inside its interval).

The paper's agents are mapped to ours by ``--agents`` (default: ``safe``,
``agile``, ``dqn-lattice`` and ``ddpg``, the paper-setting end-to-end agent);
``--variants`` names other end-to-end columns to judge in its place, each in
a column of its own.  Writes ``claims.md`` and ``claims.json`` beside the scores.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from jaxfrenet import stats as S
from jaxfrenet.config import ConfigError

RESULTS = Path(__file__).resolve().parent / "results" / "evaluation"

PAPER_AGENTS = ("Safe Baseline", "Agile Baseline", "Discrete RL", "End-to-end RL")
SAFE, AGILE, DRL, E2E = PAPER_AGENTS
OTHERS = lambda a: [x for x in PAPER_AGENTS if x != a]

# (id, scenario set, metric, what the paper says, [(x, y): x > y])
CLAIMS = (
    ("T1", "table", "speed", "The Agile Baseline is the fastest", [(AGILE, x) for x in OTHERS(AGILE)]),
    ("T2", "table", "speed", "The Safe Baseline is the slowest", [(x, SAFE) for x in OTHERS(SAFE)]),
    ("T3", "table", "safety", "The Safe Baseline is the safest", [(SAFE, x) for x in OTHERS(SAFE)]),
    ("T4", "table", "safety", "The Agile Baseline is the least safe", [(x, AGILE) for x in OTHERS(AGILE)]),
    ("T5", "table", "comfort", "The Safe Baseline is the most comfortable", [(SAFE, x) for x in OTHERS(SAFE)]),
    ("T6", "table", "comfort", "The Agile Baseline is the least comfortable", [(x, AGILE) for x in OTHERS(AGILE)]),
    ("T7", "table", "average", "End-to-end RL has the best Average", [(E2E, x) for x in OTHERS(E2E)]),
    ("T8", "table", "average", "Discrete RL's Average is above the Agile Baseline's", [(DRL, AGILE)]),
    ("C1", "case1", "speed", "Case 1: both RL agents drive faster than both baselines",
     [(r, b) for r in (DRL, E2E) for b in (SAFE, AGILE)]),
    ("C2", "case2", "speed", "Case 2: the end-to-end agent escapes the slow pair, faster than every other agent",
     [(E2E, x) for x in OTHERS(E2E)]),
    ("C3", "case3", "safety", "Case 3: the Safe Baseline, which keeps its lane, is safer than the agents that merge",
     [(SAFE, x) for x in OTHERS(SAFE)]),
)


def _load(scores_dir: Path, name: str) -> dict:
    path = scores_dir / f"scores-{name}.npz"
    if not path.exists():
        raise ConfigError(f"{path} is missing: run python -m jaxfrenet.evaluate scenarios={name} "
                          f"out_dir={scores_dir} first")
    with np.load(path) as z:
        out = {}
        for key in z.files:
            label, metric = key.rsplit("/", 1)
            out.setdefault(label, {})[metric] = z[key].astype(np.float64)
    return out


def judge(claim, scores: dict, mapping: dict, resamples: int = S.NUM_RESAMPLES) -> dict:
    """A claim's verdict and its comparisons under ``mapping`` (paper agent -> our label)."""
    cid, _, metric, text, pairs = claim
    rows = []
    for i, (x, y) in enumerate(pairs):
        a, b = mapping[x], mapping[y]
        for label in (a, b):
            if label not in scores:
                raise ConfigError(f"claim {cid} needs agent {label!r}, which the scores do not hold "
                                  f"(they hold {', '.join(sorted(scores))})")
        d = S.paired_difference(scores[a][metric], scores[b][metric], num_resamples=resamples, seed=i)
        rows.append({"x": x, "y": y, "ours": [a, b], "difference": d.mean, "ci95": [d.low, d.high]})
    if all(r["ci95"][0] > 0 for r in rows):
        verdict = "confirmed"
    elif any(r["ci95"][1] < 0 for r in rows):
        verdict = "contradicted"
    else:
        verdict = "not resolved"
    return {"id": cid, "claim": text, "metric": metric, "verdict": verdict, "comparisons": rows}


def markdown(results: dict, columns: list[str], set_name: str, n: int) -> str:
    lines = [f"The paper's orderings on our agents: Table II claims on the `{set_name}` set ({n} scenarios), "
             "case-study claims on cases 1-3. Each cell: the verdict, then the weakest comparison "
             "(x - y, [95 % interval]).", "",
             "| | claim | metric | " + " | ".join(f"with `{c}`" for c in columns) + " |",
             "|---|---|---|" + "---|" * len(columns)]
    for cid in [c[0] for c in CLAIMS]:
        per = [results[c][cid] for c in columns]
        cells = []
        for r in per:
            weakest = min(r["comparisons"], key=lambda c: c["ci95"][0])
            lo, hi = weakest["ci95"]
            short = lambda name: (name.replace(" Baseline", "").replace("End-to-end RL", "E2E")
                                  .replace("Discrete RL", "DRL"))
            dec = 1 if abs(weakest["difference"]) >= 0.1 else 2       # a small lead still shows its sign
            cells.append(f"**{r['verdict']}** ({short(weakest['x'])} - {short(weakest['y'])}: "
                         f"{weakest['difference']:+.{dec}f} [{lo:+.{dec}f}, {hi:+.{dec}f}])")
        lines.append(f"| {cid} | {per[0]['claim']} | {per[0]['metric']} | " + " | ".join(cells) + " |")
    count = {c: sum(results[c][cid]["verdict"] == "confirmed" for cid in results[c]) for c in columns}
    lines += ["", "Confirmed: " + ", ".join(f"{n} of {len(CLAIMS)} with `{c}`" for c, n in count.items()) + "."]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scores", type=Path, default=RESULTS, help="folder of evaluate's scores-<set>.npz")
    ap.add_argument("--set", default="test", help="the random scenario set of the Table II claims")
    ap.add_argument("--agents", default="safe,agile,dqn-lattice,ddpg",
                    help="our labels for Safe Baseline, Agile Baseline, Discrete RL, End-to-end RL")
    ap.add_argument("--variants", default="", help="other end-to-end labels, each judged in a column of its own")
    ap.add_argument("--resamples", type=int, default=S.NUM_RESAMPLES)
    args = ap.parse_args(argv)
    try:
        ours = [a.strip() for a in args.agents.split(",")]
        if len(ours) != 4:
            raise ConfigError(f"--agents takes four labels (safe, agile, discrete, end-to-end), got {len(ours)}")
        columns = [ours[3]] + [v.strip() for v in args.variants.split(",") if v.strip()]
        sets = {"table": _load(args.scores, args.set)}
        sets.update({c: _load(args.scores, c) for c in ("case1", "case2", "case3")})
        results = {}
        for col in columns:
            mapping = dict(zip(PAPER_AGENTS, ours[:3] + [col]))
            results[col] = {c[0]: judge(c, sets[c[1]], mapping, args.resamples) for c in CLAIMS}
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n = next(iter(sets["table"].values()))["speed"].shape[1]
    text = markdown(results, columns, args.set, n)
    (args.scores / "claims.md").write_text(text + "\n")
    (args.scores / "claims.json").write_text(json.dumps({"set": args.set, "agents": ours, "columns": columns,
                                                         "results": results}, indent=1))
    print(text)
    print(f"wrote {args.scores / 'claims.md'} and claims.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
