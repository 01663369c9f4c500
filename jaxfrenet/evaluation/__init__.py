"""Library evaluation: policies scored on fixed scenarios, and the paper's tables with intervals.

* :mod:`.rollout` -- the named scenario sets and :func:`evaluate_policy` /
  :func:`make_evaluator`, which run a policy on a batch of scenarios (each
  environment's first episode) and return the per-episode Speed / Safety /
  Comfort scores of :mod:`jaxfrenet.metrics`; :func:`summarise` averages them;
* :mod:`.tables` -- every :class:`Agent` scored on the same scenarios as
  ``[seeds, scenarios]`` matrices (:func:`score_matrices`), and :func:`table`,
  which turns them into means with 95 % intervals and paired comparisons
  (:mod:`jaxfrenet.stats`), written as Markdown, CSV and bar charts.

The command ``python -m jaxfrenet.evaluate`` (:mod:`jaxfrenet.evaluate`) loads
the agents and writes the tables.
"""
from jaxfrenet.evaluation.rollout import (
                                          EVAL_SEED,
                                          RANDOM_SETS,
                                          development_set,
                                          evaluate_policy,
                                          make_evaluator,
                                          scenario_set,
                                          summarise,
                                          test_set,
                                          validation_set,
)
from jaxfrenet.evaluation.tables import (
                                          CASES,
                                          PAPER_TABLE,
                                          ROWS,
                                          TABLE_METRICS,
                                          Agent,
                                          bar_chart,
                                          initial_states,
                                          markdown_table,
                                          means,
                                          score_matrices,
                                          table,
                                          write_csv,
)

__all__ = ["EVAL_SEED", "RANDOM_SETS", "scenario_set", "test_set", "development_set", "validation_set",
           "evaluate_policy", "make_evaluator", "summarise", "CASES", "PAPER_TABLE", "ROWS", "TABLE_METRICS", "Agent",
           "initial_states", "score_matrices", "table", "markdown_table", "write_csv", "bar_chart", "means"]
