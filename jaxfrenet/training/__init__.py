"""The parts of the training front end that :mod:`jaxfrenet.train` (the command and its loop) runs.

* :mod:`.runlog` -- the run's log: ``metrics.csv`` and TensorBoard events, ``episodes.npz``
  (the training episodes' MA100), the learning-curve plot;
* :mod:`.validation` -- Table II scores of every seed during training (what picks ``best.jfc``)
  and of the final policies;
* :mod:`.summary` -- ``summary.json``, the ``runs.jsonl`` line and the one-line report;
* :mod:`.safety` -- what stops a run cleanly: the run-directory lock, SIGINT / SIGTERM, the
  hang watchdog and the check for non-finite parameters.
"""
