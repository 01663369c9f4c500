"""``python -m benchmarks quick|full``: the whole benchmark suite, one command.

Each part writes JSON with the machine's description to ``benchmarks/results/``
and a plot; ``python -m benchmarks.readme_table`` then rewrites the README's and the docs'
performance tables from those files (no hand-typed figures).

    quick   ~10 min on 2 cores: the headline figures at reduced budgets
    full    the complete sweeps and the 10-minute training runs (hours)
"""
from __future__ import annotations

import argparse
import importlib
import sys
import time

PARTS = {
    # part: (module, quick argv, full argv)
    "env_throughput": ("benchmarks.env_throughput", ["--envs", "1", "512", "4096", "--repeats", "2",
                                                     "--target-seconds", "0.6", "--apis", "batch", "vmap"],
                       ["--envs", "1", "64", "512", "4096", "16384", "--repeats", "5", "--apis", "batch", "vmap",
                        "gymnax"]),
    "env_throughput_realism": ("benchmarks.env_throughput",
                               ["--envs", "4096", "--presets", "paper", "--realism", "ideal", "realistic",
                                "--leader-search", "all_pairs", "lane_order", "--repeats", "2", "--target-seconds",
                                "0.6", "--out", "env_throughput_realism"],
                               ["--envs", "64", "512", "4096", "16384", "--presets", "paper", "--realism", "ideal",
                                "realistic", "--leader-search", "all_pairs", "lane_order", "--repeats", "5", "--out",
                                "env_throughput_realism"]),
    "gym_vector": ("benchmarks.gym_vector", ["--envs", "64", "4096", "--repeats", "1"],
                   ["--envs", "64", "512", "4096"]),
    "highway_env": ("benchmarks.highway_env_speed", ["--seconds", "8"], ["--seconds", "30"]),
    # the peers that are not installed are listed as missing (pip install -e ".[peers]"; HighJax: see performance.md)
    "peers": ("benchmarks.peers", ["--envs", "1", "16", "256", "4096", "--repeats", "1", "--target-seconds", "0.5"],
              []),
    "roofline": ("benchmarks.roofline", ["--repeats", "3"], []),
    "planner": ("benchmarks.planner_throughput", ["--envs", "4096"], ["--envs", "256", "1024", "4096", "16384"]),
    "devices": ("benchmarks.devices", ["--envs", "4096"], ["--envs", "4096", "16384", "--presets", "paper",
                                                           "reference"]),
    "compile_memory": ("benchmarks.compile_memory", ["--envs", "4096", "16384"], ["--envs", "4096", "16384"]),
    "learning": ("benchmarks.learning", ["--budget", "quick"], ["--budget", "full"]),
    "sweep": ("benchmarks.sweep", ["--steps", "20000"], []),
    "plots": ("benchmarks.plots", [], []),
    # quick: the figures that need no trained run; full: all of them (trained runs at figures' defaults)
    "figures": ("benchmarks.figures", ["only=lattice,corridors,table2,curves"], []),
}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("budget", choices=["quick", "full"])
    ap.add_argument("--only", nargs="+", choices=list(PARTS), help="run only these parts")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    for name, (module, quick, full) in PARTS.items():
        if args.only and name not in args.only:
            continue
        print(f"\n=== {name} ({args.budget}) ===", flush=True)
        t = time.perf_counter()
        importlib.import_module(module).main(quick if args.budget == "quick" else full)
        print(f"--- {name}: {time.perf_counter() - t:.0f} s", flush=True)
    print(f"\nall parts: {time.perf_counter() - t_all:.0f} s")
    from benchmarks import readme_table
    readme_table.main([])


if __name__ == "__main__":
    sys.exit(main())
