"""``python -m jaxfrenet.train`` as a user meets it: subprocesses with tiny budgets.

Every run shares the session's persistent XLA compilation cache (conftest.py),
so the repeated runs of the resume tests compile once.
"""
import csv
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_one_line_error, optional_extra
from test_export import check_export

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet import train as T
from jaxfrenet import xla_flags
from jaxfrenet.training.runlog import episode_moving_average
from jaxfrenet.training.safety import HANG_STATUS, RunDirLock, Watchdog

# Small but real: every algorithm's own update path, a few chunks, a quick development-set evaluation.
TINY = {
    "ppo": ["num_envs=16", "algo.num_steps=8", "algo.num_minibatches=2", "total_timesteps=768"],
    "a2c": ["num_envs=16", "total_timesteps=800"],
    "trpo": ["num_envs=16", "algo.num_steps=16", "total_timesteps=1536"],
    "ddpg": ["num_envs=16", "total_timesteps=1600", "algo.learning_starts=160", "algo.buffer_size=1600"],
    "dqn": ["num_envs=16", "total_timesteps=1600", "algo.learning_starts=160", "algo.buffer_size=1600"],
}
# The validation and development sets have the same size: one compiled evaluator serves both.
COMMON = ["chunk_updates=2", "eval_scenarios=8", "validation_scenarios=8", "progress=false", "tensorboard=false"]
TIMING_COLUMNS = {"wall_s", "chunk_s", "steps_per_s"}


def _env():
    """The subprocess's environment: the session's compilation cache and XLA flags (conftest.py: unoptimised
    LLVM code, which compiles these tiny runs about a third faster), with every program cached."""
    env = dict(os.environ)
    env.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", PYTHONUNBUFFERED="1")
    return env


# A run whose threads all park (the XLA-CPU deadlock of docs/known-issues.md, whose known cause, batched QR in
# a vmapped init, networks.orthogonal removes) is named by the watchdog (exit 124, "error: hang: ") once the
# process has idled through a chunk for hang_after_s: for the tests' tiny runs, whose chunks take seconds, this
# many.  A busy chunk is never called hung, however slow.  A second try keeps one hang of an unknown cause from
# failing the suite; two in a row fail it.
TEST_HANG_AFTER_S = 60
HANG_TRIES = 2


def train(args, timeout: float = 900, **kw):
    """``python -m jaxfrenet.train *args`` in a subprocess.  A run the watchdog ends as hung is run again
    (a fresh run from an emptied run dir, or the same resume), up to ``HANG_TRIES`` times in all."""
    args = list(args)
    if not any(a == "--help" or a.startswith(("resume=", "hang_after_s=")) for a in args):
        args.append(f"hang_after_s={TEST_HANG_AFTER_S}")
    for attempt in range(HANG_TRIES):
        out = subprocess.run([sys.executable, "-m", "jaxfrenet.train", *args], capture_output=True, text=True,
                             env=_env(), timeout=timeout, **kw)
        if attempt + 1 == HANG_TRIES or not (out.returncode == HANG_STATUS and "error: hang: " in out.stderr):
            return out
        run_dir = next((a.split("=", 1)[1] for a in args if a.startswith("run_dir=")), None)
        if run_dir and not any(a.startswith("resume=") for a in args):
            shutil.rmtree(run_dir, ignore_errors=True)


def test_help_lists_every_key_with_its_default():
    out = train(["--help"])
    assert out.returncode == 0
    text = out.stdout
    for key in ("num_envs=", "total_timesteps=", "num_seeds=", "resume=", "env.preset='paper'",
                "env.params.max_steps=100", "algo.learning_rate=", "algo.gamma=",
                "ddpg-reference       algo.total_timesteps=4500000"):
        assert key in text, key
    # Every listed key has a meaning, not just a default.
    listed = [ln for ln in text.splitlines() if ln.startswith("  ") and "=" in ln.split()[0]]
    assert len(listed) > 80
    assert all(len(ln.split(None, 1)) == 2 for ln in listed), [ln for ln in listed if len(ln.split(None, 1)) < 2]


@pytest.mark.parametrize("args, expected", [
    (["algo=ppo", "algo.lerning_rate=1e-3"], "did you mean algo.learning_rate"),
    (["num_env=64"], "did you mean num_envs"),
    (["algo=pp0"], "unknown algorithm 'pp0': choose one of ppo, a2c, trpo, ddpg, dqn (did you mean ppo?)"),
    (["num_envs=many"], "bad value 'many' for num_envs: expected int"),
    (["num_seeds=0"], "num_seeds: must be >= 1"),
    (["env.preset=paperr"], "choose one of paper, reference (did you mean paper?)"),
    (["algo=dqn", "env.action_mode=continuous"], "dqn drives the discrete action mode"),
    (["algo=ppo", "algo.num_minibatches=7"], "num_minibatches"),
    (["resume=/nonexistent/run"], "does not exist"),
    (["select_by=averge"], "choose one of auto, average, return, success (did you mean average?)"),
    (["env.params.max_steps=-5"], "bad env.params.max_steps: must be >= 1, got -5"),
    (["seed=4294967301"], "must lie in [0, 2**32)"),
    (["total_timesteps=3000000000"], "overflow the learners' int32 step counters"),
    (["run_dir=${oc.env:JAXFRENET_UNSET_VARIABLE}"], "cannot resolve run_dir"),
    # Refused by the learner while it is built: the user's setting all the same.
    (["env.preset=reference", "algo.obs_storage=frames", "num_envs=8"],
     "bad algo setting: obs_storage='frames' needs an env whose observation is a sliding window"),
    (["algo.buffer_size=100000000", "num_envs=8"], "bad algo setting: replay memory estimate 63.5"),
])
def test_bad_input_exits_2_with_one_clear_line(args, expected, in_process):
    assert_one_line_error(in_process(T.main, args), expected)


def test_bad_input_on_the_command_line_exits_2_with_one_clear_line():
    assert_one_line_error(train(["algo=ppo", "algo.lerning_rate=1e-3"]), "did you mean algo.learning_rate")


def test_episode_moving_average_matches_the_episodes_in_order():
    # Per-update episode returns (some updates end none), laid out in order:
    # the window holds the last 100 episodes, and the update it covers only
    # in part counts at that update's mean.
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 40, 60)
    counts[[3, 17, 18]] = 0
    per_episode = [rng.normal(30.0, 20.0, c) for c in counts]
    sums = np.asarray([r.sum() for r in per_episode])
    got, ended = episode_moving_average(counts, sums)
    np.testing.assert_array_equal(ended, np.cumsum(counts))
    flat = np.concatenate(per_episode)
    ended = ended.astype(int)
    for t, end in enumerate(ended):
        if end < 100:
            assert np.isnan(got[t])
            continue
        first = end - 100                                  # the window's oldest episode
        j = int(np.argmax(ended > first))                  # the update it ended in
        in_j = ended[j] - first
        want = (flat[ended[j]:end].sum() + in_j * per_episode[j].mean()) / 100
        np.testing.assert_allclose(got[t], want, rtol=1e-12)


def test_episode_moving_average_equals_a_plain_moving_average_one_episode_per_update():
    returns = np.random.default_rng(9).normal(0.0, 1.0, 400)
    got, _ = episode_moving_average(np.ones(400), returns)
    want = np.convolve(returns, np.ones(100) / 100, "valid")
    np.testing.assert_allclose(got[99:], want, rtol=1e-10)
    assert np.isnan(got[:99]).all()


@pytest.mark.slow
@pytest.mark.parametrize("algo", list(TINY))
def test_every_algorithm_runs_end_to_end(algo, tmp_path):
    run = tmp_path / algo
    # The final evaluation for one learner of each policy kind (Gaussian, deterministic, Q);
    # A2C and TRPO share PPO's policy code, and skipping theirs saves two compilations.
    evaluated = algo in ("ppo", "ddpg", "dqn")
    extra = [] if evaluated else ["eval_scenarios=0", "validation_scenarios=0"]
    out = train([f"algo={algo}", f"run_dir={run}", *TINY[algo], *COMMON, *extra])
    assert out.returncode == 0, out.stderr[-3000:]
    for name in ("config.yaml", "metrics.csv", "learning_curve.png", "summary.json"):
        assert (run / name).exists(), name
    assert R.best_checkpoint(run) is not None and R.latest_checkpoint(run) is not None
    summary = json.loads((run / "summary.json").read_text())
    if evaluated:
        ev = summary["evaluation"]
        for k in ("success_rate", "mean_return", "speed", "safety", "comfort", "average"):
            assert np.isfinite(ev[k]), k
        # best.jfc is the first chunk with the highest validation Average, and the
        # development-set evaluation is of it (and of the last chunk where that differs).
        with open(run / "metrics.csv") as f:
            val = [float(r["val_average"]) for r in csv.DictReader(f)]
        assert np.isfinite(val[-1]) and np.isfinite(val).sum() == min(15, len(val))
        chunk = int(np.nanargmax(val)) + 1
        assert summary["best"] == {"chunk": chunk, "of_chunks": len(val), "by": "validation average",
                                   "score": [max(v for v in val if np.isfinite(v))]}
        assert ev["chunk"] == chunk
        assert ("evaluation_last" in summary) == (chunk != len(val))
        check_export(run, tmp_path)          # the deterministic policy, as a jax.export artifact
    else:
        assert "evaluation" not in summary
        assert summary["best"]["by"] == "training success, then return"
    assert summary["env_steps"] > 0 and summary["steps_per_s"] > 0
    line = json.loads((tmp_path / "runs.jsonl").read_text().splitlines()[-1])
    assert line["algo"] == algo and line["env_steps"] == summary["env_steps"]
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) - 1 == int(summary["env_steps"] > 0) * len(rows[1:]) > 0
    # episodes.npz: per update, the training episodes that ended and their return sum; each
    # chunk's totals are metrics.csv's episodes and episode-weighted mean return.
    with np.load(run / "episodes.npz") as z:
        chunk, episodes, return_sum = z["chunk"], z["episodes"][:, 0], z["return_sum"][:, 0]
    with open(run / "metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert sorted(set(chunk.tolist())) == list(range(1, len(table) + 1))
    for c, r in enumerate(table, 1):
        n = episodes[chunk == c].sum()
        assert n == float(r["episodes"])
        if n:
            np.testing.assert_allclose(return_sum[chunk == c].sum() / n, float(r["episode_return"]), rtol=1e-5)
    # The paper logs' MA100 where an update is one step of every env (its episodes keep their order).
    if algo in ("ddpg", "dqn"):
        ma, ended = episode_moving_average(episodes, return_sum)
        got = summary["training_ma100"]
        assert got["window"] == 100 and got["episodes"] == [int(ended[-1])] == [int(episodes.sum())]
        np.testing.assert_array_equal(got["final"], [ma[-1]])
        if np.isfinite(ma).any():
            assert got["best"] == [np.nanmax(ma)]
        else:
            assert np.isnan(got["best"][0]) and got["best_at_env_steps"] == [None]
    else:
        assert "training_ma100" not in summary
    if algo in ("ddpg", "dqn"):
        # best.jfc holds the agent without its replay buffer, and loads as one.
        best, last = R.best_checkpoint(run), R.latest_checkpoint(run)
        assert best.stat().st_size < last.stat().st_size / 2
        policy, env, params, _ = R.load_agent(run, "best")
        obs, state = env.reset_batch(jax.random.key(0), params, 2)
        greedy = policy(state, obs, jax.random.key(1))
        assert greedy.shape[0] == 2
        # The exploring policy (the one of the training episodes) loads too.
        explore, *_ = R.load_agent(run, "best", deterministic=False)
        noisy = explore(state, obs, jax.random.key(1))
        assert noisy.shape == greedy.shape
        if algo == "ddpg":        # Gaussian action noise moves every continuous action
            assert not np.allclose(np.asarray(noisy), np.asarray(greedy))
            # A config.yaml without critic_layer_norm is a run from before it existed
            # (no LayerNorm): this run's LayerNorm checkpoint no longer fits it.
            text = (run / "config.yaml").read_text()
            assert "critic_layer_norm: true" in text
            (run / "config.yaml").write_text(text.replace("  critic_layer_norm: true\n", ""))
            with pytest.raises(R.CheckpointError, match="arrays"):
                R.load_agent(run, "best")


def _state(run):
    """The final checkpoint's arrays."""
    return R.read_arrays(R.latest_checkpoint(run))


def _metrics(run):
    lines = (run / "metrics.csv").read_text().splitlines()
    head = lines[0].split(",")
    keep = [i for i, h in enumerate(head) if h not in TIMING_COLUMNS]
    return [[row.split(",")[i] for i in keep] for row in lines[1:]]


# Validation at every 2nd of 12 chunks: a resumed run must reproduce those columns and best.jfc too.
RESUME_ARGS = ["algo=ppo", "num_envs=16", "algo.num_steps=8", "algo.num_minibatches=2",
               "total_timesteps=1536", "chunk_updates=1", "checkpoint_every_s=0", "eval_scenarios=0",
               "validation_scenarios=4", "validations=6", "progress=false", "tensorboard=false"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run = tmp_path_factory.mktemp("resume") / "full"
    out = train([*RESUME_ARGS, f"run_dir={run}"])
    assert out.returncode == 0, out.stderr[-3000:]
    return run


def _start(run, *extra):
    return subprocess.Popen([sys.executable, "-m", "jaxfrenet.train", *RESUME_ARGS, *extra, f"run_dir={run}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())


def _assert_same_run(a, b):
    sa, sb = _state(a), _state(b)
    assert len(sa) == len(sb)
    for x, y in zip(sa, sb):
        np.testing.assert_array_equal(x, y)
    assert _metrics(a) == _metrics(b)
    with np.load(a / "episodes.npz") as za, np.load(b / "episodes.npz") as zb:   # rewound, then extended
        for k in ("chunk", "episodes", "return_sum"):
            np.testing.assert_array_equal(za[k], zb[k])
    assert "val_average" in (a / "metrics.csv").read_text().splitlines()[0]
    summary = lambda run: json.loads((run / "summary.json").read_text())["best"]
    assert summary(a) == summary(b) and summary(a)["by"] == "validation average"


@pytest.mark.xdist_group("uninterrupted")     # one worker trains the fixture's run
@pytest.mark.slow
@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["ctrl-c", "sigterm"])
def test_resume_after_ctrl_c_or_sigterm_reproduces_the_uninterrupted_run(uninterrupted, tmp_path, signum, status):
    run = tmp_path / "interrupted"
    p = _start(run)
    assert p.stdout.readline().startswith("compiling")      # the signal during compilation:
    p.send_signal(signum)                                     # the first chunk runs, then a checkpoint
    out, err = p.communicate(timeout=600)
    assert p.returncode == status, err[-2000:]
    assert "interrupted: checkpoint written" in out and "Traceback" not in err
    done = len((run / "metrics.csv").read_text().splitlines()) - 1
    assert 1 <= done < 6 and not (run / "summary.json").exists()
    resumed = train([f"resume={run}", "progress=false"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    _assert_same_run(uninterrupted, run)


def _tensorboard_scalars(run):
    """{tag: {step: value}} as TensorBoard reads the run's events files, in the order they were written.

    A file that opens with a SessionLog START at step ``s`` purges the steps ``>= s`` read before it.
    """
    from tensorboardX.proto import event_pb2
    scalars: dict = {}
    for path in sorted(run.glob("events.out.tfevents.*"), key=lambda p: (p.stat().st_mtime_ns, p.name)):
        data, pos = path.read_bytes(), 0
        while pos + 12 <= len(data):
            (n,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
            pos += 12 + n + 4                                # length, its CRC, the record, its CRC
            if event.HasField("session_log") and event.session_log.status == event_pb2.SessionLog.START:
                for steps in scalars.values():
                    for step in [s for s in steps if s >= event.step]:
                        del steps[step]
            for value in event.summary.value:
                steps = scalars.setdefault(value.tag, {})
                assert event.step not in steps, f"{value.tag} logged twice at step {event.step}"
                steps[event.step] = value.simple_value
    return scalars


@pytest.mark.xdist_group("uninterrupted")     # one worker trains the fixture's run
@pytest.mark.slow
def test_resume_after_sigkill_between_checkpoints_reproduces_the_run(uninterrupted, tmp_path):
    """Also with TensorBoard on: the resumed run's events hold each step once, as metrics.csv."""
    tensorboard = optional_extra("tensorboardX", "tensorboard") is not None
    run = tmp_path / "killed"
    p = _start(run, "tensorboard=true")
    first = run / "checkpoints" / "ckpt-000001.jfc"
    deadline = time.time() + 600
    while not first.exists() and p.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    p.kill()
    p.communicate()
    assert not (run / "summary.json").exists(), "the run finished before it could be killed"
    resumed = train([f"resume={run}", "progress=false"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    _assert_same_run(uninterrupted, run)
    if tensorboard:
        assert len(list(run.glob("events.out.tfevents.*"))) == 2        # one per process
        lines = (run / "metrics.csv").read_text().splitlines()
        head, rows = lines[0].split(","), [ln.split(",") for ln in lines[1:]]
        steps = [int(float(r[head.index("env_steps")])) for r in rows]
        returns = [float(r[head.index("episode_return")] or "nan") for r in rows]
        want = {s: v for s, v in zip(steps, returns) if np.isfinite(v)}
        logged = _tensorboard_scalars(run)["episode_return"]
        assert sorted(logged) == sorted(want) and len(want) >= 6
        np.testing.assert_allclose([logged[s] for s in sorted(want)], [want[s] for s in sorted(want)], rtol=1e-6)


@pytest.mark.slow
def test_a_second_run_into_a_live_run_dir_exits_2_at_once(tmp_path):
    """The run dir is locked for the first run's life, its compilation included."""
    run = tmp_path / "live"
    long_run = [a for a in RESUME_ARGS if not a.startswith("total_timesteps=")] + ["total_timesteps=100000000"]
    first = subprocess.Popen([sys.executable, "-m", "jaxfrenet.train", *long_run, f"run_dir={run}"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        assert first.stdout.readline().startswith("compiling")       # the first run holds the lock
        for args in ([*RESUME_ARGS, f"run_dir={run}"], [f"resume={run}"]):
            second = train(args)
            assert second.returncode == 2 and "is in use by a live run (pid" in second.stderr, second.stderr
            assert len(second.stderr.strip().splitlines()) == 1
        t = time.perf_counter()                  # the refusal itself, without the interpreter's start
        with pytest.raises(C.ConfigError, match="is in use by a live run"), RunDirLock(run):
            pass
        assert time.perf_counter() - t < 1.0
    finally:
        first.kill()
        first.communicate()
    # The lock went with the killed process; the next holder removes what it left half-written.
    stale = [run / "metrics.csv.x1y2.tmp", run / "checkpoints" / "ckpt-000009.jfc.x3y4.tmp"]
    for path in stale:
        path.parent.mkdir(exist_ok=True)
        path.write_text("left by a killed writer")
    with RunDirLock(run):
        assert not any(path.exists() for path in stale)


@pytest.mark.slow
def test_non_finite_parameters_stop_the_run_without_saving_them(tmp_path):
    """A learning rate of 1e30 diverges in the first chunk: exit 3, one line, no checkpoint of it."""
    run = tmp_path / "diverged"
    out = train([*RESUME_ARGS, "validation_scenarios=0", "algo.learning_rate=1e30", f"run_dir={run}"])
    assert out.returncode == 3, out.stderr[-2000:]
    err = out.stderr.strip()
    assert len(err.splitlines()) == 1 and "non-finite parameters after chunk 1 (seed index [0])" in err, err
    assert "last good checkpoint is none" in err
    assert R.latest_checkpoint(run) is None and R.best_checkpoint(run) is None
    assert len((run / "metrics.csv").read_text().splitlines()) == 2        # the chunk that diverged is logged


def test_non_finite_losses_count_only_where_the_learner_learned():
    from jaxfrenet.training.safety import nonfinite_losses
    nan = float("nan")
    warm = {"critic_loss": [[nan], [nan], [1.0]], "actor_loss": [[nan], [nan], [2.0]], "grad_steps": [[0], [0], [4]],
            "episode_return": [[nan], [nan], [nan]]}
    assert nonfinite_losses(warm) == []                       # NaN before learning_starts, and not a loss
    warm["critic_loss"][2] = [float("inf")]
    assert nonfinite_losses(warm) == ["critic_loss"]
    assert nonfinite_losses({"value_loss": [[0.5, nan]], "policy_loss": [[0.1, 0.2]]}) == ["value_loss"]


# Loaded by the supervised child processes of the test below (through PYTHONPATH): the child's second
# chunk sits idle until the watchdog ends it, once (the marker file), as the XLA-CPU deadlock would.
_STALL_ONCE = """
import os
_marker = os.environ.get("JAXFRENET_TEST_STALL_ONCE")
if _marker and os.environ.get("JAXFRENET_SUPERVISED") == "1":
    import time
    from jaxfrenet.training import safety
    _end_chunk = safety.Watchdog.end_chunk

    def _stalling_end_chunk(self):
        if len(self.durations) == 1 and not os.path.exists(_marker):
            open(_marker, "w").close()
            time.sleep(600)
        _end_chunk(self)

    safety.Watchdog.end_chunk = _stalling_end_chunk
"""


@pytest.mark.xdist_group("uninterrupted")     # one worker trains the fixture's run
@pytest.mark.slow
def test_supervise_restarts_a_hung_run_from_its_last_checkpoint(uninterrupted, tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_STALL_ONCE)
    env = _env()
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), env.get("PYTHONPATH", "")) if p)
    env["JAXFRENET_TEST_STALL_ONCE"] = str(tmp_path / "stalled")
    run = tmp_path / "supervised"
    out = subprocess.run([sys.executable, "-m", "jaxfrenet.train", *RESUME_ARGS, "supervise=true", "hang_after_s=2",
                          f"run_dir={run}"], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "stalled").exists(), out.stderr[-3000:]
    assert "error: hang: " in out.stderr and "supervise: restart 1 of 3 from ckpt-000001.jfc" in out.stderr
    _assert_same_run(uninterrupted, run)        # the hung chunk replayed: as if it never hung


@pytest.mark.xdist_group("uninterrupted")     # one worker trains the fixture's run
@pytest.mark.slow
def test_a_corrupt_checkpoint_is_named_and_never_silently_restarted(uninterrupted, tmp_path):
    import shutil
    run = tmp_path / "corrupt"
    shutil.copytree(uninterrupted, run)
    last = R.latest_checkpoint(run)
    blob = bytearray(last.read_bytes())
    blob[-100] ^= 0xFF
    last.write_bytes(bytes(blob))
    before = (run / "metrics.csv").read_text()
    out = train([f"resume={run}", "progress=false"])
    assert out.returncode == 2
    assert str(last) in out.stderr and "corrupt" in out.stderr and "Traceback" not in out.stderr
    assert (run / "metrics.csv").read_text() == before        # nothing was overwritten
    # The same file through the library: a clear error too.
    with pytest.raises(R.CheckpointError, match="checksum"):
        R.load_checkpoint(last, None)


@pytest.mark.xdist_group("uninterrupted")     # one worker trains the fixture's run
@pytest.mark.slow
def test_a_new_run_refuses_to_overwrite_an_existing_one(uninterrupted):
    out = train([*RESUME_ARGS, f"run_dir={uninterrupted}"])
    assert out.returncode == 2 and "already holds a run" in out.stderr


# ``python -m jaxfrenet.train`` under an audit hook (the processes of a multi-host run): every open for
# writing, rename, removal and directory made below the watched directory is recorded, and written to
# a file outside it at exit.
AUDITED_TRAIN = """
import os, runpy, sys
watched, report, *args = sys.argv[1:]
WRITE = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
seen = []
def hook(event, a):
    if event == "open" and isinstance(a[0], (str, os.PathLike)):
        writing = (a[2] or 0) & WRITE or any(c in (a[1] or "") for c in "wax+")
        if writing and os.path.abspath(a[0]).startswith(watched):
            seen.append(f"open {a[0]}")
    elif event in ("os.rename", "os.remove", "os.mkdir"):
        path = a[1] if event == "os.rename" else a[0]          # rename: (src, dst, ...), the others (path, ...)
        if os.path.abspath(path).startswith(watched):
            seen.append(f"{event} {path}")
sys.addaudithook(hook)
sys.argv = ["jaxfrenet.train", *args]
try:
    runpy.run_module("jaxfrenet.train", run_name="__main__", alter_sys=True)
finally:
    with open(report, "w") as f:
        f.write("\\n".join(seen))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_all(procs: dict, timeout: float) -> dict:
    """Each process's return code (None: killed); one that fails ends the rest (they would wait for it)."""
    deadline = time.monotonic() + timeout
    while any(p.poll() is None for p in procs.values()) and time.monotonic() < deadline:
        if any(p.poll() not in (None, 0) for p in procs.values()):
            deadline = min(deadline, time.monotonic() + 5)
        time.sleep(0.2)
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.wait()
    return {name: p.returncode if p.returncode is not None and p.returncode >= 0 else None
            for name, p in procs.items()}


@pytest.mark.slow
def test_two_cpu_devices_train_like_one(tmp_path):
    """num_devices=2 (forced host devices) reproduces the 1-device run within float tolerance, and two
    jax.distributed processes of one CPU device each, into one run dir, reproduce the 2-device run
    bit for bit (the same mesh, the same programs), with process 1 writing nothing there."""
    args = ["algo=ppo", "num_envs=16", "algo.num_steps=8", "algo.num_minibatches=2", "total_timesteps=512",
            "chunk_updates=2", "eval_scenarios=8", "validation_scenarios=8", "progress=false", "tensorboard=false"]
    # The session's XLA flags (unoptimised LLVM code, conftest.py). What is compared (one mesh, laid
    # out three ways) does not depend on them: optimised too, the two processes reproduce the 2-device
    # run bit for bit.
    flags = _env().get("XLA_FLAGS", "")
    runs = {"dev1": tmp_path / "dev1", "dev2": tmp_path / "dev2", "procs": tmp_path / "procs" / "run"}
    procs, logs = {}, {name: open(tmp_path / f"{name}.stderr", "w") for name in ("dev1", "dev2", "process0",
                                                                                  "process1")}
    for n in (1, 2):         # all four processes at once: the two of the distributed run wait on each other
        env = {**_env(), "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=2"}
        procs[f"dev{n}"] = subprocess.Popen(
            [sys.executable, "-m", "jaxfrenet.train", *args, f"num_devices={n}", f"run_dir={runs[f'dev{n}']}"],
            stdout=subprocess.DEVNULL, stderr=logs[f"dev{n}"], env=env)
    port, watched = _free_port(), str(tmp_path / "procs")
    for i in (0, 1):
        env = {**_env(), "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=1",
               "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": str(i)}
        procs[f"process{i}"] = subprocess.Popen(
            [sys.executable, "-c", AUDITED_TRAIN, watched, str(tmp_path / f"writes{i}.txt"), *args,
             "distributed=true", "num_devices=0", f"run_dir={runs['procs']}"],
            stdout=subprocess.DEVNULL, stderr=logs[f"process{i}"], env=env)
    codes = _wait_all(procs, timeout=900)
    for name, f in logs.items():
        f.close()
        assert codes[name] == 0, f"{name} ended with {codes[name]}: {Path(f.name).read_text()[-3000:]}"
    # Process 0 wrote the run dir (the audit hook sees its writes); process 1 wrote nothing there.
    writes = [(tmp_path / f"writes{i}.txt").read_text().splitlines() for i in (0, 1)]
    assert writes[1] == [], writes[1][:5]
    written = {Path(w.split(" ", 1)[1]).name.split(".")[0] for w in writes[0]}
    assert {"config", "metrics", "episodes", "summary", "runs", "best", "ckpt-000002"} <= written, written
    assert (runs["procs"].parent / "runs.jsonl").read_text().count("\n") == 1
    head = [h for h in (runs["dev1"] / "metrics.csv").read_text().splitlines()[0].split(",") if h not in TIMING_COLUMNS]
    a, b, c = _metrics(runs["dev1"]), _metrics(runs["dev2"]), _metrics(runs["procs"])
    assert b == c                    # every logged value, validation scores included, as text
    for row_a, row_b in zip(a, b):
        for name, x, y in zip(head, row_a, row_b):
            if name != "num_devices":
                np.testing.assert_allclose(float(x), float(y), rtol=1e-4, atol=1e-5, err_msg=name)
    for x, y, z in zip(_state(runs["dev1"]), _state(runs["dev2"]), _state(runs["procs"])):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(y, z)
    summaries = [json.loads((runs[k] / "summary.json").read_text()) for k in ("dev2", "procs")]
    assert summaries[0]["evaluation"] == summaries[1]["evaluation"]


def test_distributed_is_read_from_the_config_before_jax_starts(tmp_path):
    """``distributed`` comes from the command line or a resumed run's config.yaml, read without a JAX
    backend (jax.distributed must start before one); a process that cannot start it gets one line."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("algo_name: ppo\ndistributed: true\n")
    assert T.wants_distributed(["algo=ppo", "distributed=true"]) and T.wants_distributed([f"resume={run}"])
    assert not T.wants_distributed(["algo=ppo"]) and not T.wants_distributed([f"resume={tmp_path / 'none'}"])
    assert not T.wants_distributed(["distributed=maybe"])          # resolve() names the bad value
    code = ("import sys; from jax._src import xla_bridge; from jaxfrenet import train as T; "
            "print(T.wants_distributed(sys.argv[1:]), xla_bridge.backends_are_initialized())")
    out = subprocess.run([sys.executable, "-c", code, f"resume={run}"], capture_output=True, text=True, env=_env())
    assert out.stdout.split() == ["True", "False"], out.stderr[-2000:]
    named = ("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")        # no processes named: none found
    env = {k: v for k, v in _env().items() if not k.startswith(named)}
    for extra, expected in (({}, "set JAX_COORDINATOR_ADDRESS="),
                            ({"JAX_NUM_PROCESSES": "two"}, "bad value 'two' for the environment variable JAX_NUM_")):
        out = subprocess.run([sys.executable, "-m", "jaxfrenet.train", "distributed=true",
                              f"run_dir={tmp_path / 'x'}"], capture_output=True, text=True, env={**env, **extra})
        assert_one_line_error(out, expected)
    assert not (tmp_path / "x").exists()


def test_asking_for_more_devices_than_exist_is_a_clear_error(tmp_path):
    out = train(["algo=ppo", "num_devices=64", f"run_dir={tmp_path / 'x'}"])
    assert out.returncode == 2 and "only 1 device(s) available" in out.stderr
    assert "xla_force_host_platform_device_count" in out.stderr


def _without_the_scheduler_flag():
    """The subprocess's environment without the XLA-CPU scheduler flag that conftest.py sets."""
    env = _env()
    flags = env.get("XLA_FLAGS", "").split()
    env["XLA_FLAGS"] = " ".join(f for f in flags if not f.startswith(xla_flags.SCHEDULER_FLAG))
    return env


@pytest.mark.slow
def test_multi_seed_dqn_on_the_reference_preset_does_not_hang(tmp_path):
    """Regression: this run deadlocked XLA-CPU before its first chunk under the default scheduler,
    every time (all threads parked, 0 % CPU): its vmapped init's batched QR factorisations, which
    networks.orthogonal now makes one at a time.  The subprocess gets no scheduler flag from the tests
    (``python -m jaxfrenet.train`` sets its own)."""
    args = ["algo=dqn", "env.preset=reference", "num_seeds=2", "num_envs=128", "total_timesteps=1280",
            "eval_scenarios=0", "validation_scenarios=4", "progress=false", "tensorboard=false",
            f"run_dir={tmp_path / 'run'}"]
    try:
        out = subprocess.run([sys.executable, "-m", "jaxfrenet.train", *args], capture_output=True, text=True,
                             env=_without_the_scheduler_flag(), timeout=300)
    except subprocess.TimeoutExpired:
        pytest.fail("two-seed DQN on the reference preset hung (the XLA-CPU deadlock of a batched QR is back)")
    assert out.returncode == 0, out.stderr[-3000:]
    # Each seed is validated; best.jfc is the chunk with the best mean over seeds of the
    # validation return (the reference preset's select_by=auto: it is compared by return).
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    per_seed = np.array([[float(r[f"val_mean_return_seed{i}"]) for i in (0, 1)] for r in rows])
    np.testing.assert_allclose([float(r["val_mean_return"]) for r in rows], per_seed.mean(axis=1), rtol=1e-6)
    best = json.loads((tmp_path / "run" / "summary.json").read_text())["best"]
    assert best["by"] == "validation return"
    assert best["chunk"] == int(np.nanargmax(per_seed.mean(axis=1))) + 1


def test_the_train_command_sets_the_scheduler_flag_before_jax_starts_and_keeps_the_users_flags():
    """Importing ``jaxfrenet.train`` sets no flag and starts no JAX backend; its ``main`` (run as
    ``python -m`` runs it) then adds the flag first thing, so XLA's CPU backend starts with it."""
    code = ("import os, runpy, sys\n"
            "import jaxfrenet.train\n"
            "from jax._src import xla_bridge\n"
            "print('@import', xla_bridge.backends_are_initialized(), os.environ.get('XLA_FLAGS', ''))\n"
            "sys.argv = ['jaxfrenet.train', '--help']\n"
            "try:\n"
            "    runpy.run_module('jaxfrenet.train', run_name='__main__', alter_sys=True)\n"
            "except SystemExit as e:\n"
            "    print('@status', e.code)\n"
            "print('@main', os.environ['XLA_FLAGS'])\n")

    def run(flags):
        out = subprocess.run([sys.executable, "-W", "ignore::RuntimeWarning", "-c", code], capture_output=True,
                             text=True, timeout=300, env={**_env(), "XLA_FLAGS": flags})
        lines = {ln.split()[0]: ln.split()[1:] for ln in out.stdout.splitlines() if ln.startswith("@")}
        assert lines["@status"] == ["0"], out.stderr[-2000:]
        return lines["@import"], lines["@main"]

    flag = xla_flags.SCHEDULER_FLAG
    assert run("--xla_force_host_platform_device_count=2") == (
        ["False", "--xla_force_host_platform_device_count=2"],
        ["--xla_force_host_platform_device_count=2", f"{flag}=false"])
    assert run(f"{flag}=true") == (["False", f"{flag}=true"], [f"{flag}=true"])


def _chunks(watchdog, bodies):
    for body in bodies:
        watchdog.start_chunk()
        body()
        watchdog.end_chunk()


def test_watchdog_names_a_stalled_chunk_and_not_a_busy_one():
    """A chunk parked in a sleeping host callback (idle, as in the deadlock) is hung; a busy one is not."""
    from jax.experimental import io_callback

    stalled = jax.jit(lambda x: io_callback(lambda v: (time.sleep(3.0), v)[1], jax.ShapeDtypeStruct((), x.dtype), x))
    quick = lambda: jax.block_until_ready(jnp.ones(3).sum())

    def busy():
        t = time.perf_counter()
        while time.perf_counter() - t < 1.5:
            pass

    calls = []
    with Watchdog(lambda elapsed, median: calls.append(elapsed), after_s=0.5, factor=5.0, poll_s=0.1) as wd:
        _chunks(wd, [quick, quick, busy])
        assert not calls                       # 1.5 s is > 0.5 s and > 5x the median, but the CPU was busy
        t = time.perf_counter()
        _chunks(wd, [lambda: jax.block_until_ready(stalled(jnp.float32(1.0)))])
    assert len(calls) == 1 and 0.5 < calls[0] < time.perf_counter() - t


def test_watch_first_names_a_stalled_first_chunk_and_not_a_busy_one():
    """With no finished chunk there is no median: ``watch_first`` (CPU backends) calls a first chunk hung
    once the process has stayed idle through ``after_s`` of it, never a busy one; without it nothing is."""
    from jax.experimental import io_callback

    stalled = jax.jit(lambda x: io_callback(lambda v: (time.sleep(2.0), v)[1], jax.ShapeDtypeStruct((), x.dtype), x))
    jax.block_until_ready(stalled(jnp.float32(0.0)))             # compiled, outside the watched chunks
    stall = lambda: jax.block_until_ready(stalled(jnp.float32(1.0)))

    def busy():
        t = time.perf_counter()
        while time.perf_counter() - t < 1.5:
            pass

    for watch_first, bodies, hung in ((True, [busy], False), (True, [stall], True), (False, [stall], False)):
        calls = []
        with Watchdog(lambda elapsed, median: calls.append((elapsed, median)), after_s=0.5, poll_s=0.1,
                      watch_first=watch_first) as wd:
            _chunks(wd, bodies)
        assert bool(calls) == hung, (watch_first, calls)
        if hung:
            assert len(calls) == 1 and calls[0][1] is None and 0.5 < calls[0][0] < 2.0


def test_a_hung_run_ends_with_one_line_and_the_resume_command(tmp_path):
    code = (f"from jaxfrenet.training import safety; "
            f"safety.end_hung_run(__import__('pathlib').Path({str(tmp_path)!r}), 900, 2.0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == HANG_STATUS == 124
    err = out.stderr.strip()
    assert len(err.splitlines()) == 1 and "hang: a chunk has run 900 s (median 2.0 s)" in err
    assert f"resume={tmp_path}" in err
    code = code.replace("900, 2.0", "400, None")              # a first chunk: no median yet
    err = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stderr.strip()
    assert len(err.splitlines()) == 1 and "a chunk has run 400 s (no chunk had finished)" in err
