"""The statistics the benchmark scripts compute (no training here)."""
import numpy as np
import pytest

from benchmarks.ma100 import WINDOW, best_moving_average


def test_best_moving_average_matches_a_loop_over_windows():
    returns = np.random.default_rng(3).normal(40.0, 30.0, 700)
    got = best_moving_average(returns, episodes=500, shuffles=3, seed=7)
    rng = np.random.default_rng(7)
    want = []
    for _ in range(3):
        order = rng.permutation(returns)[:500]
        want.append(max(order[i:i + WINDOW].mean() for i in range(500 - WINDOW + 1)))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # A maximum over windows sits above the mean of the episodes it saw.
    assert (got > returns.mean()).all()


def test_best_moving_average_of_constant_returns_is_the_constant():
    np.testing.assert_allclose(best_moving_average(np.full(300, 12.5), 300, shuffles=2), 12.5)


def _scores(means, n_seeds=1, n=300, seed=0):
    """Synthetic per-scenario scores: label -> metric -> [seeds, n], each label at its mean on every metric."""
    noise = np.random.default_rng(seed).normal(0.0, 2.0, size=(n_seeds, n))
    return {label: {k: m + noise for k in ("speed", "safety", "comfort", "average")} for label, m in means.items()}


def test_a_claim_is_confirmed_contradicted_or_left_open_by_its_intervals():
    from benchmarks.claims import CLAIMS, judge
    t7 = next(c for c in CLAIMS if c[0] == "T7")              # End-to-end RL has the best Average
    mapping = {"Safe Baseline": "s", "Agile Baseline": "a", "Discrete RL": "d", "End-to-end RL": "e"}
    clear = _scores({"s": 80.0, "a": 75.0, "d": 78.0, "e": 90.0})
    assert judge(t7, clear, mapping, resamples=300)["verdict"] == "confirmed"
    worse = _scores({"s": 80.0, "a": 75.0, "d": 78.0, "e": 70.0})
    verdict = judge(t7, worse, mapping, resamples=300)
    assert verdict["verdict"] == "contradicted"
    assert {tuple(c["ours"]) for c in verdict["comparisons"]} == {("e", "s"), ("e", "a"), ("e", "d")}
    tie = _scores({"s": 80.0, "a": 75.0, "d": 78.0, "e": 80.0})     # same noise: e - s is exactly 0
    assert judge(t7, tie, mapping, resamples=300)["verdict"] == "not resolved"


def test_generated_blocks_of_the_readme_and_the_docs_are_current():
    """Each block between <!-- name:start/end --> holds what benchmarks.readme_table writes there."""
    from benchmarks import readme_table
    stale = [str(p.relative_to(readme_table.ROOT)) for p in readme_table.TARGETS
             if readme_table.render(p) != p.read_text()]
    assert not stale, f"run python -m benchmarks.readme_table: {stale} out of date"


def test_the_realism_comparison_pairs_each_scenario_across_settings(tmp_path):
    """benchmarks.realism: change = realistic - ideal per scenario, a tie where its interval holds zero."""
    from benchmarks import realism
    rng = np.random.default_rng(0)
    base = rng.uniform(80, 100, size=(1, 400))
    metrics = ("speed", "safety", "comfort", "average", "collision")
    ideal = {"safe": {m: base.copy() for m in metrics}}
    realistic = {"safe": {m: base.copy() for m in metrics}}
    realistic["safe"]["safety"] = base - 5.0 + rng.normal(0, 0.1, base.shape)   # worse on every scenario
    realistic["safe"]["comfort"] = base + rng.normal(0, 3.0, base.shape)        # noise around no change
    out = realism.compare(ideal, realistic, resamples=500)["safe"]["metrics"]
    assert out["safety"]["change"]["mean"] == pytest.approx(-5.0, abs=0.05)
    assert out["safety"]["change"]["ci95"][1] < 0 and not out["safety"]["change"]["tie"]
    assert out["comfort"]["change"]["tie"]
    table = realism.markdown({"agents": realism.compare(ideal, realistic, resamples=200)})
    assert "| safe |" in table and "(tie)" in table
    # missing scores: one line and exit 2
    assert realism.main(["--ideal", str(tmp_path), "--realistic", str(tmp_path)]) == 2


def test_a_results_name_may_be_a_path_and_may_end_in_json(tmp_path, monkeypatch):
    """``--out NAME`` of every benchmark: a bare name lands in benchmarks/results, a path where it
    says (its folder made), and ``x.json`` is ``x.json``, not ``x.json.json``."""
    import json

    from benchmarks import _common
    monkeypatch.setattr(_common, "RESULTS", tmp_path / "results")
    assert _common.write("bare", {"a": 1}) == tmp_path / "results" / "bare.json"
    assert _common.write(str(tmp_path / "elsewhere" / "named.json"), {"a": 2}) == tmp_path / "elsewhere" / "named.json"
    out = json.loads((tmp_path / "elsewhere" / "named.json").read_text())
    assert out["a"] == 2 and out["machine"]["cores"] >= 1
    assert sorted(p.name for p in tmp_path.rglob("*.json*")) == ["bare.json", "named.json"]


def test_the_peers_benchmark_runs_jaxfrenet_and_reports_a_missing_peer(tmp_path, monkeypatch):
    """benchmarks.peers at one env: both jaxfrenet APIs measured, a peer that cannot be imported listed
    under ``missing`` with its reason (not a crash, no row), the comparison and the docs blocks built."""
    import json
    import sys

    from benchmarks import _common, peers, readme_table
    monkeypatch.setattr(_common, "RESULTS", tmp_path)
    monkeypatch.setattr(readme_table, "RESULTS", tmp_path)
    monkeypatch.setitem(sys.modules, "highjax", None)          # import highjax now raises ImportError
    peers.main(["--peers", "jaxfrenet", "highjax", "--envs", "1", "--target-seconds", "1e-4", "--repeats", "1"])
    out = json.loads((tmp_path / "peers.json").read_text())
    assert {"machine", "settings", "versions", "missing", "rows", "best", "comparison"} <= set(out)
    assert "highjax" in out["missing"] and "pip install" in out["missing"]["highjax"]
    assert {(r["peer"], r["api"], r["num_envs"]) for r in out["rows"]} == {("jaxfrenet", "batch", 1),
                                                                            ("jaxfrenet", "vmap", 1)}
    for r in out["rows"]:
        assert r["steps_per_s"] > 0 and r["sim_s_per_step"] == 1.0 and r["vehicles"] == 20
        assert r["vehicle_s_per_wall_s"] == pytest.approx(r["steps_per_s"] * 21)
    assert [c["num_envs"] for c in out["comparison"]] == [1] and out["comparison"][0]["same_batch"] == {}
    section = readme_table.peers_section()
    assert "not measured: HighJax" in section and "| 1 |" in section
    assert "jaxfrenet" in readme_table.peers_summary()


def test_the_peers_comparison_names_who_is_ahead_at_each_batch_size():
    from benchmarks.peers import compare
    row = lambda peer, api, n, sps, threads=None: {"peer": peer, "api": api, "num_envs": n, "threads": threads,
                                                   "steps_per_s": sps, "vehicle_s_per_wall_s": 21.0 * sps}
    rows = [row("jaxfrenet", "batch", 1, 1000.0), row("jaxfrenet", "vmap", 1, 900.0),
            row("jaxfrenet", "batch", 4, 8000.0), row("jaxfrenet", "vmap", 4, 9000.0),
            row("envpool", "make_gymnasium", 1, 800.0, 1), row("envpool", "make_gymnasium", 4, 4000.0, 1),
            row("envpool", "make_gymnasium", 4, 5000.0, 2)]
    at1, at4 = compare(rows)
    assert at1["jaxfrenet_api"] == "batch" and at1["same_batch"]["envpool"]["ahead"] == "jaxfrenet"
    assert at1["peer_best"]["envpool"]["num_envs"] == 4 and at1["peer_best"]["envpool"]["threads"] == 2
    assert at1["peer_best"]["envpool"]["ahead"] == "envpool" and at1["peer_best"]["envpool"]["ratio"] == 0.2
    assert at4["jaxfrenet_api"] == "vmap" and at4["same_batch"]["envpool"]["ratio"] == pytest.approx(1.8)


def test_the_roofline_scales_cost_analysis_by_each_loops_trip_count():
    """XLA's cost_analysis counts a while body once; loop_factors finds the trip count in the HLO."""
    import jax
    import jax.numpy as jnp

    from benchmarks.roofline import loop_factors
    x = jnp.ones((64, 64))
    once = jax.jit(lambda a: jnp.tanh(a @ a)).lower(x).compile()
    looped = jax.jit(lambda a: jax.lax.fori_loop(0, 7, lambda i, y: jnp.tanh(y @ a), a)).lower(x).compile()
    assert looped.cost_analysis()["flops"] == pytest.approx(once.cost_analysis()["flops"], rel=0.05)
    f = loop_factors(looped.as_text())
    assert f["flops_factor"] == pytest.approx(7.0, rel=0.01)
    assert f["flops_once"] == pytest.approx(once.cost_analysis()["flops"], rel=0.05)
    assert loop_factors(once.as_text())["flops_factor"] == 1.0


def test_the_roofline_benchmark_runs_at_a_tiny_size(tmp_path, monkeypatch):
    import json

    from benchmarks import _common, readme_table, roofline
    monkeypatch.setattr(_common, "RESULTS", tmp_path)
    monkeypatch.setattr(readme_table, "RESULTS", tmp_path)
    roofline.main(["--envs", "4", "--repeats", "1", "--calls", "1", "--matmul", "64", "--stream-mib", "1"])
    out = json.loads((tmp_path / "roofline.json").read_text())
    assert {"machine", "settings", "step", "peak", "bandwidth", "roofline"} <= set(out)
    st, ro = out["step"], out["roofline"]
    assert st["flops"] >= st["cost_analysis_flops"] > 0 and st["bytes"] > 0 and st["step_s"] > 0
    assert st["flops_factor"] > 1.0                 # the env's ticks run in a loop
    assert 0 < ro["fraction_of_peak_flops"] and 0 < ro["fraction_of_bandwidth"] and ro["bound"] in ("compute", "memory")
    assert "of the roofline" in readme_table.roofline_summary() and "| fraction of the roofline" in \
        readme_table.roofline_section()
