"""One figure per benchmark part, from ``benchmarks/results/*.json`` (PNG beside each file)."""
from __future__ import annotations

import json

from benchmarks._common import RESULTS


def _load(name):
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def main(argv=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    made = []
    env, hw = _load("env_throughput"), _load("highway_env")
    if env:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for preset in sorted({r["preset"] for r in env["rows"]}):
            rows = sorted((r for r in env["rows"] if r["preset"] == preset), key=lambda r: r["num_envs"])
            ax.plot([r["num_envs"] for r in rows], [r["steps_per_s"] for r in rows], "o-", label=f"jaxfrenet {preset}")
        for r in (hw or {}).get("rows", []):
            ax.axhline(r["steps_per_s"], ls="--", lw=1, color="0.4")
            ax.text(1.1, r["steps_per_s"] * 1.15, f"highway-env {r['env']}", fontsize=7, color="0.3")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("parallel environments")
        ax.set_ylabel("environment steps / s")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(RESULTS / "env_throughput.png", dpi=120)
        made.append("env_throughput.png")
    learn = _load("learning")
    if learn:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
        for r in learn["rows"]:
            c = r["curve"]
            label = f"{r['algo']} ({r['preset']})"
            axes[0].plot([x["wall_s"] for x in c], [x["success_rate"] for x in c], label=label)
            axes[1].plot([x["env_steps"] for x in c], [x["episode_return"] for x in c], label=label)
        axes[0].set_xlabel("training wall-clock (s)")
        axes[0].set_ylabel("training success rate")
        axes[0].axhline(0.8, ls=":", color="k", lw=1)
        axes[1].set_xlabel("environment steps")
        axes[1].set_ylabel("mean episode return")
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(RESULTS / "learning.png", dpi=120)
        made.append("learning.png")
    for name, key, label in (("planner_throughput", "jax_candidates_per_s", "candidates / s"),
                             ("devices", "steps_per_s", "environment steps / s"),
                             ("compile_memory", "peak_rss_mib", "peak RSS (MiB)")):
        data = _load(name)
        if not data:
            continue
        fig, ax = plt.subplots(figsize=(6, 3.0))
        labels = [" ".join(str(r.get(k, "")) for k in ("what", "preset", "devices", "num_envs") if k in r)
                  for r in data["rows"]]
        ax.bar(range(len(labels)), [r[key] for r in data["rows"]])
        ax.set_xticks(range(len(labels)))
        ax.set_xticklabels(labels, rotation=20, fontsize=7)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        fig.savefig(RESULTS / f"{name}.png", dpi=120)
        made.append(f"{name}.png")
    print("plots:", ", ".join(made) if made else "none (no results yet)")


if __name__ == "__main__":
    main()
