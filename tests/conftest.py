"""Shared, session-scoped environments and compiled functions.

Compilation dominates test time on CPU, so every compiled function a test
needs is built once here and reused.  Across processes -- the pytest-xdist
workers, the ``python -m jaxfrenet.train`` subprocesses and the notebook
kernels -- one persistent XLA compilation cache serves the whole session, so
that a program two of them compile (the notebooks train the same smoke runs
as the end-to-end train tests) is compiled once.
"""
import functools
import importlib
import os
import shutil
import tempfile
import types

import jax
import pytest

from jaxfrenet import HighwayEnv, xla_flags

# Before any test's JAX computation, as jaxfrenet's commands do (docs/known-issues.md); the
# `python -m jaxfrenet.train` subprocesses and notebook kernels inherit it.
xla_flags.disable_concurrency_optimized_scheduler()

# Unoptimised LLVM code (XLA's backend optimisation level 0) for the whole session, subprocesses and
# notebook kernels included: compiling is most of the tests' time on CPU, and at level 0 it takes about
# a third less.  A program that runs long rather than compiles long asks for optimised code itself
# (``compiler_options=OPTIMISED``).  Results differ from optimised code's in the last bits, so a
# comparison bit for bit is between programs compiled at the same level.  A level the caller set wins.
_OPT_LEVEL_FLAG = "--xla_backend_optimization_level"
if _OPT_LEVEL_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_OPT_LEVEL_FLAG}=0".strip()
OPTIMISED = {"xla_backend_optimization_level": 3}       # XLA's default level

B = 64          # batch used by the contract tests

# CI installs every optional extra and sets this: there a missing extra fails its tests instead of
# skipping them, so the adapters the README advertises are always checked.
REQUIRE_EXTRAS = os.environ.get("JAXFRENET_TEST_EXTRAS") == "1"


def optional_extra(module: str, extra: str, *, skip: bool = False):
    """``module`` imported, or ``None`` (``skip=True``: the test skips) when the ``extra`` is not installed.

    With ``JAXFRENET_TEST_EXTRAS=1`` a missing extra raises instead.
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        if REQUIRE_EXTRAS:
            raise
        if skip:
            pytest.skip(f"needs the {extra!r} extra: pip install 'jaxfrenet[{extra}]'")
        return None

# The longest tests, longest first (``pytest -n 2 --durations=0`` on a quiet 2-core machine, with
# the shared compilation cache below): run first, so that with ``pytest -n 2`` neither worker is
# left with one of them at the end while the other idles (longest-first scheduling).
_LONGEST_FIRST = (
    "tests/test_notebooks.py::test_each_notebook_runs_top_to_bottom[02",     # DDPG's run, reused by 03
    "tests/test_train.py::test_two_cpu_devices_train_like_one",              # four processes
    "tests/test_train.py::test_every_algorithm_runs_end_to_end",
    "tests/test_notebooks.py::test_each_notebook_runs_top_to_bottom",        # 01
    "tests/test_runs.py::test_a_checkpoint_writer_killed_at_random_points",
    "tests/test_env.py::test_no_nan_or_inf_over_1000_random_steps",
    "tests/test_env.py::test_vmap_with_a_shared_key",
    "tests/test_gymnax.py::test_purejaxrl_style_ppo",
    "tests/test_train.py::test_supervise_restarts_a_hung_run",
    "tests/test_env.py::test_vmapped_single_env_calls_run_the_batched_program",
    "tests/test_env.py::test_single_env_api_jits_vmaps",
    "tests/test_train.py::test_multi_seed_dqn_on_the_reference_preset",
)


CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"


def pytest_configure(config):
    """One session-wide compilation cache: created by the first process (the
    xdist controller), inherited by everything it starts, removed at the end.
    A cache the caller set (``JAX_COMPILATION_CACHE_DIR``) is used and kept.
    (JAX writes an entry in place, without a lock; a process that reads one
    another is still writing fails to load it, warns, and compiles instead.)"""
    if not os.environ.get(CACHE_ENV):
        os.environ[CACHE_ENV] = config._jaxfrenet_xla_cache = tempfile.mkdtemp(prefix="jaxfrenet-tests-xla-")
    jax.config.update("jax_compilation_cache_dir", os.environ[CACHE_ENV])


def pytest_unconfigure(config):
    owned = getattr(config, "_jaxfrenet_xla_cache", None)
    if owned:
        shutil.rmtree(owned, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    rank = lambda item: next((i for i, p in enumerate(_LONGEST_FIRST) if item.nodeid.startswith(p)),
                             len(_LONGEST_FIRST))
    items.sort(key=rank)      # stable: the rest keep their collection order


@functools.cache
def make_env(preset="paper", action_mode="continuous", **kw):
    return HighwayEnv(preset, action_mode=action_mode, **dict(kw))


@functools.cache
def compiled_step(env):
    """jit(step_batch) with the params as an argument (compiled once per env and shape)."""
    return jax.jit(env.step_batch)


@functools.cache
def compiled_reset(env, num_envs):
    return jax.jit(lambda key, params: env.reset_batch(key, params, num_envs))


@functools.cache
def compiled_single_env(env):
    """The single-env API compiled once per env, for every test that calls it:
    ``reset``/``step`` (one env) and ``vreset``/``vstep`` (vmapped over envs: keys, states and
    actions batched, params shared)."""
    return types.SimpleNamespace(reset=jax.jit(env.reset), step=jax.jit(env.step),
                                 vreset=jax.jit(jax.vmap(env.reset, in_axes=(0, None))),
                                 vstep=jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None))))


ENV_CONFIGS = [("paper", "continuous"), ("paper", "discrete"), ("reference", "continuous"),
               ("reference", "discrete")]


@pytest.fixture(scope="session", params=ENV_CONFIGS, ids=lambda c: f"{c[0]}-{c[1]}")
def env(request):
    return make_env(*request.param)


@pytest.fixture
def in_process(capsys, tmp_path, monkeypatch):
    """``in_process(main, args)``: a command's ``main`` called in this process, from an empty working
    directory, as a ``subprocess.run`` result (``returncode``, ``stdout``, ``stderr``).  A command refuses
    bad input inside ``main`` (:func:`jaxfrenet.commands.run`), so the cases of a bad-input table run
    here, without a Python and JAX start-up each; one case per command also runs as a subprocess."""
    def call(main, args):
        monkeypatch.chdir(tmp_path)
        capsys.readouterr()
        status = main(list(args))
        out = capsys.readouterr()
        return types.SimpleNamespace(returncode=status, stdout=out.out, stderr=out.err)
    return call


def assert_one_line_error(out, expected, status=2):
    """A command-line refusal (a ``subprocess.run`` or :func:`in_process` result): exit ``status``, one
    stderr line containing ``expected``, no traceback."""
    assert out.returncode == status, out.stderr[-3000:]
    err = out.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert expected in err, err


def folded_rollout(env, params, num_envs, steps, act, fold, init):
    """A whole rollout as one compiled function ``run(key) -> acc``.

    It resets ``num_envs`` environments, then runs ``steps`` auto-resetting ``step_batch`` calls
    in one ``lax.scan``, the actions from ``act(key)``; each step's outputs
    ``(obs, state, reward, terminated, truncated, info)`` are folded into the accumulator
    (starting at ``init``) by ``fold(acc, outputs) -> acc``.  One program, compiled once:
    no per-step dispatch, and no per-step outputs kept.  Optimised code: these rollouts run
    long (thousands of steps), and run several times faster optimised.
    """
    @functools.partial(jax.jit, compiler_options=OPTIMISED)
    def run(key):
        _, state = env.reset_batch(key, params, num_envs)

        def body(carry, k):
            state, acc = carry
            ka, ks = jax.random.split(k)
            out = env.step_batch(ks, state, act(ka), params)
            return (out[1], fold(acc, out)), None

        (_, acc), _ = jax.lax.scan(body, (state, init), jax.random.split(key, steps))
        return acc

    return run
