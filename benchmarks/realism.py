"""How each agent's Table II moves between the ideal and the realistic setting, with paired intervals.

    python -m jaxfrenet.evaluate agents=... scenarios=all out_dir=benchmarks/results/evaluation
    python -m jaxfrenet.evaluate agents=... scenarios=all env.realism=realistic \\
        out_dir=benchmarks/results/evaluation-realistic
    python -m benchmarks.realism                  # reads both folders' scores-test.npz

Both evaluations drive the same scenario set with the same keys, so scenario
``i`` starts from the same ego, lanes and vehicle types in both settings (the
realistic one adds its drivers' aggressiveness, cut-ins and the tracked ego).
The change of a metric is therefore a paired difference, realistic minus
ideal, over seeds and scenarios (:func:`jaxfrenet.stats.paired_difference`);
a change whose 95 % interval holds zero is a tie.  Writes
``benchmarks/results/realism.json`` and ``realism.md``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS
from jaxfrenet import stats as S

METRICS = (("speed", "Speed"), ("safety", "Safety"), ("comfort", "Comfort"), ("average", "Average"),
           ("collision", "Collision %"))


def _scores(folder: Path, name: str) -> dict:
    path = folder / f"scores-{name}.npz"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run python -m jaxfrenet.evaluate ... out_dir={folder} first")
    with np.load(path) as z:
        out = {}
        for key in z.files:
            label, metric = key.rsplit("/", 1)
            out.setdefault(label, {})[metric] = np.asarray(z[key], np.float64)
    return out


def _settings(folder: Path, name: str) -> dict:
    path = folder / f"table-{name}.json"
    return json.loads(path.read_text()) if path.exists() else {}


def compare(ideal: dict, realistic: dict, resamples: int = S.NUM_RESAMPLES) -> dict:
    """``{label: {metric: {"ideal", "realistic", "change"}}}`` for the agents in both, each an interval."""
    out = {}
    for label in [a for a in ideal if a in realistic]:
        rows = {}
        for i, (key, _) in enumerate(METRICS):
            a, b = ideal[label][key], realistic[label][key]
            if a.shape != b.shape:
                raise ValueError(f"{label}/{key}: the two evaluations scored {a.shape} and {b.shape} "
                                 "(seeds, scenarios); run both on the same agents and scenario set")
            iv = lambda x: S.interval(x, num_resamples=resamples, seed=i)
            d = S.paired_difference(b, a, num_resamples=resamples, seed=100 + i)
            rows[key] = {name: {"mean": v.mean, "ci95": [v.low, v.high]}
                         for name, v in (("ideal", iv(a)), ("realistic", iv(b)), ("change", d))}
            rows[key]["change"]["tie"] = bool(d.low <= 0.0 <= d.high)
        out[label] = {"seeds": int(ideal[label]["safety"].shape[0]),
                      "scenarios": int(ideal[label]["safety"].shape[1]), "metrics": rows}
    return out


def markdown(result: dict, metrics=("safety", "comfort")) -> str:
    titles = dict(METRICS)
    head = ["agent"] + [f"{titles[m]} {w}" for m in metrics for w in ("ideal", "realistic", "change")]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    fmt = lambda v, sign="": f"{v['mean']:{sign}.1f} [{v['ci95'][0]:{sign}.1f}, {v['ci95'][1]:{sign}.1f}]"
    for label, r in result["agents"].items():
        cells = []
        for m in metrics:
            x = r["metrics"][m]
            change = fmt(x["change"], "+") + (" (tie)" if x["change"]["tie"] else "")
            cells += [fmt(x["ideal"]), fmt(x["realistic"]), change]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.realism", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ideal", type=Path, default=RESULTS / "evaluation")
    ap.add_argument("--realistic", type=Path, default=RESULTS / "evaluation-realistic")
    ap.add_argument("--set", default="test", help="the scenario set both folders scored")
    ap.add_argument("--resamples", type=int, default=S.NUM_RESAMPLES)
    ap.add_argument("--out", default="realism")
    args = ap.parse_args(argv)
    try:
        ideal, realistic = _scores(args.ideal, args.set), _scores(args.realistic, args.set)
        agents = compare(ideal, realistic, args.resamples)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not agents:
        print(f"error: no agent is in both {args.ideal} and {args.realistic}", file=sys.stderr)
        return 2
    settings = _settings(args.realistic, args.set)
    result = {"scenario_set": args.set, "ideal": str(args.ideal), "realistic": str(args.realistic),
              "baseline_perception": settings.get("baseline_perception", {}),
              "confidence": S.CONFIDENCE, "resamples": args.resamples, "agents": agents}
    text = markdown(result, tuple(k for k, _ in METRICS[:4]))
    out = RESULTS / f"{args.out}.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(text + "\n")
    print(text)
    print(f"\nwrote {out} and {out.with_suffix('.md').name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
