"""Every figure of ``docs/gallery.md``, regenerated into ``benchmarks/results/figures/``.

    python -m benchmarks.figures                                  # all of them
    python -m benchmarks.figures only=lattice,corridors,table2    # those that need no trained run
    python -m benchmarks.figures ddpg=runs/ddpg-s0 dqn=runs/dqn-lattice-s0

=============================  ======================================  =========================
file                           what                                    needs
=============================  ======================================  =========================
``fig6-case-studies.png``      the paper's Fig. 6 beside its Table I   ``ddpg=``, ``dqn=`` runs
``fig6-case-studies.json``     that figure's per-episode scores
``fig2-lattice.png``           Fig. 2: the lattice of one step         the baselines only
``fig3-corridors.png``         Fig. 3: s-t and d-t corridors           the baselines only
``table2-test.png``            Table II: bars, 95 % intervals, paper   ``table=`` (a results file)
``learning-curves.png``        validation score and success, 5 seeds   ``learning_curves.json``
``learning_curves.json``       the curves' data, from the runs'        ``curves=`` runs, else the
                               ``metrics.csv``                         committed file
``drive.gif``                  the end-to-end agent beside a baseline  ``ddpg=`` run
=============================  ======================================  =========================

Keys (``key=value``): ``ddpg``, ``dqn`` (run directories: the end-to-end and
the discrete agent, seed 0 of each), ``curves`` (``label:glob,...`` of the
learning curves' runs), ``table`` (a ``table-<set>.json`` of
``python -m jaxfrenet.evaluate``), ``scene`` (the case study of Figs. 2 and
3), ``gif_scenario``, ``gif_baseline``, ``gif_seconds``, ``only`` (a
comma-separated subset of fig6, lattice, corridors, table2, curves, gif),
``out_dir``.  A figure whose trained runs are absent stops the command before
it draws anything, with one line naming the key to pass.  Bad input exits 2.
"""
from __future__ import annotations

import glob
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")                    # a command: no display, and no notebook backend to keep

from benchmarks._common import RESULTS, machine  # noqa: E402
from jaxfrenet import config as C  # noqa: E402
from jaxfrenet import runs as R  # noqa: E402
from jaxfrenet.agents import baselines as BL  # noqa: E402
from jaxfrenet.env.highway import HighwayEnv  # noqa: E402
from jaxfrenet.env.scenarios import CASE_STUDIES, case_study_state  # noqa: E402
from jaxfrenet.render import charts, drive, figures  # noqa: E402
from jaxfrenet.render.scene import _plt  # noqa: E402

RUNS = "/tmp/s15/runs"
DEFAULTS = {
    "ddpg": f"{RUNS}/ddpg-s0",
    "dqn": f"{RUNS}/dqn-lattice-s0",
    "curves": f"dqn-lattice:{RUNS}/dqn-lattice-s[0-9],ddpg:{RUNS}/ddpg-s[0-9],"
              f"ddpgfd+state-critic:{RUNS}/ddpgfd-state-s[0-9]",
    "table": str(RESULTS / "evaluation" / "table-test.json"),
    "scene": "case2",
    "gif_scenario": "case1",
    "gif_baseline": "agile",
    "gif_seconds": "8",
    "only": "fig6,lattice,corridors,table2,curves,gif",
    "out_dir": str(RESULTS / "figures"),
}
FIGURES = ("fig6", "lattice", "corridors", "table2", "curves", "gif")
CASES = ("case1", "case2", "case3")


def parse(args) -> dict:
    values = dict(DEFAULTS)
    for a in args:
        key, sep, value = a.partition("=")
        if not sep:
            raise C.ConfigError(f"bad argument {a!r}: arguments are key=value, e.g. ddpg=runs/ddpg-s0")
        if key not in DEFAULTS:
            raise C.ConfigError(f"unknown key {key!r}: allowed keys are {', '.join(DEFAULTS)}"
                                + C.suggest(key, DEFAULTS))
        values[key] = value
    values["only"] = [x.strip() for x in values["only"].split(",") if x.strip()]
    for x in values["only"]:
        if x not in FIGURES:
            raise C.ConfigError(f"bad value {x!r} in only: choose from {', '.join(FIGURES)}" + C.suggest(x, FIGURES))
    if values["scene"] not in CASE_STUDIES:
        raise C.ConfigError(f"bad value {values['scene']!r} for scene: one of {', '.join(CASE_STUDIES)}")
    if values["gif_baseline"] not in BL.STYLES:
        raise C.ConfigError(f"bad value {values['gif_baseline']!r} for gif_baseline: safe or agile")
    drive.check_scenario(values["gif_scenario"], "gif_scenario")
    try:
        values["gif_seconds"] = float(values["gif_seconds"])
    except ValueError:
        raise C.ConfigError(f"bad value {values['gif_seconds']!r} for gif_seconds: a number") from None
    needs = {"fig6": ("ddpg", "dqn"), "gif": ("ddpg",)}
    for fig, keys in needs.items():
        for key in keys if fig in values["only"] else ():
            if not (Path(values[key]) / "config.yaml").exists():
                raise C.ConfigError(f"{fig} needs a trained run: {values[key]} is not a run directory (pass "
                                    f"{key}=<run_dir>, or leave {fig} out with only=)")
    if "table2" in values["only"] and not Path(values["table"]).exists():
        raise C.ConfigError(f"table2 needs {values['table']} (python -m jaxfrenet.evaluate writes it; pass table=)")
    return values


def curve_runs(spec: str) -> dict:
    """``label:glob,...`` as ``{label: [run dirs]}``; labels whose glob matches nothing are left out."""
    out = {}
    for part in spec.split(","):
        label, sep, pattern = part.partition(":")
        if not sep or not label or not pattern:
            raise C.ConfigError(f"bad curves entry {part!r}: label:glob")
        dirs = sorted(d for d in glob.glob(pattern) if (Path(d) / "metrics.csv").exists())
        if dirs:
            out[label] = dirs
    return out


def baselines_env():
    env = HighwayEnv("paper")
    return env, env.default_params


def save(fig, path: Path, made: list):
    fig.savefig(path, dpi=figures.DPI)
    _plt().close(fig)
    made.append(path)


def run(values: dict) -> list[Path]:
    out = Path(values["out_dir"])
    out.mkdir(parents=True, exist_ok=True)
    made: list[Path] = []
    env, params = baselines_env()
    if "fig6" in values["only"]:
        agents = {}
        for name in ("safe", "agile"):
            act = BL.make_policy(env, params, name)
            agents[name] = ((lambda s, o, k, act=act: act(s)), env, params)
        for label, key in (("dqn-lattice", "dqn"), ("ddpg", "ddpg")):
            policy, e, p, _ = R.load_agent(values[key])
            agents[label] = (policy, e, p)
        episodes = figures.case_episodes(CASES, agents)
        save(figures.draw_cases(episodes, agents), out / "fig6-case-studies.png", made)
        scores = {case: {label: {k: round(ep.scores[k], 2) for k in ("speed", "safety", "comfort", "average")}
                         | {"outcome": ep.outcome, "seconds": round(float(ep.t[-1]), 1)}
                         for (c, label), ep in episodes.items() if c == case} for case in CASES}
        payload = {"machine": machine(), "unix_time": time.time(), "what": "each agent's episode of each case "
                   "study (seed 0 of a learned agent), keyed as python -m jaxfrenet.evaluate's",
                   "runs": {"dqn-lattice": values["dqn"], "ddpg": values["ddpg"]}, "scores": scores}
        R.atomic_write(out / "fig6-case-studies.json", json.dumps(payload, indent=1))
        made.append(out / "fig6-case-studies.json")
    if "lattice" in values["only"] or "corridors" in values["only"]:
        state = case_study_state(env, values["scene"], 1, params)[1]
        if "lattice" in values["only"]:
            save(figures.lattice_figure(env, state, env_params=params), out / "fig2-lattice.png", made)
        if "corridors" in values["only"]:
            save(figures.corridor_figure(env, state, env_params=params), out / "fig3-corridors.png", made)
    if "table2" in values["only"]:
        table = json.loads(Path(values["table"]).read_text())
        save(charts.table_chart(table), out / f"table2-{table['scenario_set'].replace(':', '-')}.png", made)
    if "curves" in values["only"]:
        data_path = out / "learning_curves.json"
        found = curve_runs(values["curves"])
        if found:
            curves = charts.learning_curves(found)
            R.atomic_write(data_path, json.dumps({"what": "per chunk of updates: env steps, and each seed's "
                                                  "validation average score (%) and training success rate "
                                                  "(fraction), from the runs' metrics.csv", "curves": curves},
                                                 indent=1))
            made.append(data_path)
        elif data_path.exists():
            print(f"note: no run of curves={values['curves']} found; drawing the committed {data_path}")
            curves = json.loads(data_path.read_text())["curves"]
        else:
            raise C.ConfigError(f"curves needs runs (curves=label:glob,...) or {data_path}")
        save(charts.learning_chart(curves), out / "learning-curves.png", made)
    if "gif" in values["only"]:
        made.append(drive.gif_from_run(values["ddpg"], out / "drive.gif", values["gif_baseline"],
                                       values["gif_scenario"], values["gif_seconds"]))
    return made


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help", "help") for a in args):
        print(__doc__)
        return 0
    try:
        values = parse(args)
        made = run(values)
    except (C.ConfigError, R.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for path in made:
        print(f"wrote {path} ({path.stat().st_size / 1e3:,.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
