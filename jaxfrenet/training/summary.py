"""The end of a run: ``summary.json``, its line in the parent directory's ``runs.jsonl``, the
learning curve, and the one line the command prints (:func:`finish`, :func:`one_line`)."""
from __future__ import annotations

import json
import time

import numpy as np

from jaxfrenet import config as C
from jaxfrenet import runs as R

__all__ = ["finish", "one_line"]


def finish(cfg, env, acfg, evaluator, state, best, log, wall, compile_s, validation_s, run_dir, num_chunks,
           training_ma=None, sweep=None, write: bool = True) -> dict:
    """Writes ``summary.json`` (scoring the handed-on policy on the development set), the learning
    curve and the ``runs.jsonl`` line; returns the summary.

    ``best``: ``(best.jfc's metadata or None, its policy state or None)``; ``log``: the run's
    :class:`~jaxfrenet.training.runlog.MetricsLog`; ``evaluator``: its
    :class:`~jaxfrenet.training.validation.Evaluator`; ``training_ma``: ``training_ma100``
    (:meth:`~jaxfrenet.training.runlog.EpisodeLog.moving_average`) or None; ``sweep``: the
    :class:`~jaxfrenet.sweep.Sweep` of a sweep run; ``write``: False on processes other than 0 of a
    multi-host run, which score the policies with process 0 (the scores are collectives) and write nothing.
    """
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
    if not write:
        return summary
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


def one_line(s: dict) -> str:
    """The command's last line: steps, speed, the development-set scores and the run directory."""
    ev = s.get("evaluation")
    best = s.get("best")
    which = f" of chunk {best['chunk']}/{best['of_chunks']} (best.jfc)" if best else ""
    tail = (f", development-set success{which} {ev['success_rate']:.1%} (Speed {ev['speed']:.0f} / Safety "
            f"{ev['safety']:.0f} / Comfort {ev['comfort']:.0f}, Average {ev['average']:.1f})" if ev else "")
    return (f"{s['algo']} on {s['env_preset']}: {s['env_steps']:,} env steps in {s['wall_s']:.0f} s "
            f"({s['steps_per_s']:,.0f} steps/s){tail} -> {s['run_dir']}")
