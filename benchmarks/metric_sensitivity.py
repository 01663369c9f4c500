"""What the metric scale does: Table II under other readings of the paper's unstated constants.

    python -m benchmarks.metric_sensitivity --agents "safe,agile,ddpg:runs/ddpg-s*"
    python -m benchmarks.metric_sensitivity --budget quick          # baselines, 200 scenarios

The paper gives no values for TTC_min, max jerk, max yaw rate or max speed
error (:mod:`jaxfrenet.metrics` says which we chose and why).  This scores the
same rollouts under every combination of

* ``TTC_min`` in {1, 2, 3} s, and the episode's own minimum TTC
  (``MetricParams.ttc_min_from_episode``);
* ``max_jerk`` in {2, 5, 10} m/s^3

(all readings from one rollout per agent: stacked
:class:`~jaxfrenet.metrics.MetricParams`), on the development set, never the
sealed test set: this is a diagnosis of the instrument, and its constants
are not chosen from it.  For each reading it reports every agent's Safety,
Comfort and Average with their 95 % intervals, and the spread of the
Averages (largest minus smallest agent mean), against the paper's 17 points
(52 to 69).  Writes ``results/metric_sensitivity.json`` and ``.md``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

import jax
import numpy as np

from benchmarks._common import RESULTS, machine
from jaxfrenet import metrics as M
from jaxfrenet import stats as S
from jaxfrenet.config import ConfigError
from jaxfrenet.env.highway import HighwayEnv
from jaxfrenet.evaluate import EVAL_SEED, initial_states, load_agents, parse_agents
from jaxfrenet.runs import CheckpointError

TTC_MIN = (1.0, 2.0, 3.0, "episode")
MAX_JERK = (2.0, 5.0, 10.0)
PAPER_SPREAD = 69 - 52         # the paper's Table II Averages span 52 (Agile) to 69 (End-to-end RL)


def readings(target_speed: float):
    """``[(ttc_min, max_jerk)]`` and their stacked MetricParams; the rest at the defaults."""
    combos = list(itertools.product(TTC_MIN, MAX_JERK))
    params = [M.MetricParams(target_speed=target_speed, max_jerk=j,
                             ttc_min=1.0 if t == "episode" else t, ttc_min_from_episode=t == "episode")
              for t, j in combos]
    return combos, M.stack(params)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="safe,agile", help="as python -m jaxfrenet.evaluate agents=")
    ap.add_argument("--budget", choices=("quick", "full"), default="full")
    ap.add_argument("--scenarios", type=int, default=None, help="development scenarios (quick 200, full 1000)")
    ap.add_argument("--out", default="metric_sensitivity")
    args = ap.parse_args(argv)
    num = args.scenarios or (200 if args.budget == "quick" else 1000)
    t0 = time.perf_counter()
    try:
        agents = parse_agents(args.agents)
        combos, stacked = readings(float(HighwayEnv("paper").default_params.v_target))
        loaded = load_agents(agents, metric_params=stacked)
        scores = {}
        for agent in loaded:
            obs, state = initial_states("development", agent, num)
            per_seed = agent.score(state, obs, jax.random.key(EVAL_SEED))      # each [K, B]
            scores[agent.label] = {k: np.stack([np.asarray(s[k], np.float64) for s in per_seed])
                                   for k in ("speed", "safety", "comfort", "average")}   # [S, K, B]
            print(f"  {agent.label}: {len(per_seed)} seed(s) x {num} scenarios, {time.perf_counter() - t0:.0f} s",
                  flush=True)
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = []
    for i, (ttc, jerk) in enumerate(combos):
        row = {"ttc_min": ttc, "max_jerk": jerk, "agents": {}}
        for label, m in scores.items():
            row["agents"][label] = {}
            for k in m:
                iv = S.interval(m[k][:, i], seed=i)
                row["agents"][label][k] = {"mean": iv.mean, "ci95": [iv.low, iv.high]}
        avgs = [a["average"]["mean"] for a in row["agents"].values()]
        row["average_spread"] = max(avgs) - min(avgs)
        row["ranking"] = sorted(row["agents"], key=lambda a: -row["agents"][a]["average"]["mean"])
        rows.append(row)
    payload = {"machine": machine(), "scenario_set": "development", "n_scenarios": num, "budget": args.budget,
               "agents": list(scores), "paper_average_spread": PAPER_SPREAD, "rows": rows,
               "defaults": {"ttc_min": 1.0, "max_jerk": 5.0}}
    out = RESULTS / f"{args.out}.json"
    out.write_text(json.dumps(payload, indent=1))
    text = markdown(payload)
    (RESULTS / f"{args.out}.md").write_text(text + "\n")
    print(text)
    print(f"wrote {out} and {args.out}.md in {time.perf_counter() - t0:.0f} s")
    return 0


def markdown(p: dict) -> str:
    labels = p["agents"]
    head = "| TTC_min | max jerk | " + " | ".join(f"{a}: Safety / Comfort / Average" for a in labels) + \
           " | spread of Averages | ranking by Average |"
    lines = [f"Table II under other metric constants: `{p['scenario_set']}` set, {p['n_scenarios']} scenarios, "
             "means (95 % intervals in the JSON). Ours are TTC_min 1 s, max jerk 5 m/s^3; the paper's "
             f"Averages spread over {p['paper_average_spread']} points.", "", head,
             "|---|---|" + "---|" * (len(labels) + 2)]
    for r in p["rows"]:
        ttc = "episode min" if r["ttc_min"] == "episode" else f"{r['ttc_min']:g} s"
        mark = " (ours)" if (r["ttc_min"], r["max_jerk"]) == (1.0, 5.0) else ""
        cells = [" / ".join(f"{r['agents'][a][k]['mean']:.1f}" for k in ("safety", "comfort", "average"))
                 for a in labels]
        lines.append(f"| {ttc}{mark} | {r['max_jerk']:g} | " + " | ".join(cells) +
                     f" | {r['average_spread']:.1f} | {' > '.join(r['ranking'])} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
