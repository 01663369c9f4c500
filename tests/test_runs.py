"""Run-directory files: checkpoint format versions, the software record, concurrent writers, killed writers."""
import dataclasses
import json
import random
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet.agents.networks import EncoderConfig

STATE = {"w": jnp.arange(6.0).reshape(2, 3), "key": jax.random.key(3), "n": jnp.int32(7)}


def _with_header(path, **changes):
    """Rewrites a checkpoint's JSON header with ``changes`` (the payload and its checksum untouched)."""
    blob = path.read_bytes()
    start = len(R.MAGIC) + 8
    n = int.from_bytes(blob[len(R.MAGIC):start], "little")
    header = {**json.loads(blob[start:start + n]), **changes}
    head = json.dumps(header).encode()
    path.write_bytes(R.MAGIC + len(head).to_bytes(8, "little") + head + blob[start + n:])


def test_checkpoint_round_trip_records_the_software_that_wrote_it(tmp_path):
    path = R.save_checkpoint(tmp_path / "c.jfc", STATE, {"chunk": 3})
    state, meta = R.load_checkpoint(path, STATE)
    np.testing.assert_array_equal(np.asarray(state["w"]), np.asarray(STATE["w"]))
    assert int(state["n"]) == 7 and meta["chunk"] == 3
    assert meta["written_by"] == R.software()
    assert {"jaxfrenet", "jax", "jaxlib", "backend", "cpu"} <= set(meta["written_by"])
    assert R.software_differences(meta["written_by"]) == []
    assert R.software_differences({**meta["written_by"], "jax": "0.0.1"}) == [f"jax: 0.0.1 -> {jax.__version__}"]


X86_CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 1
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse2 avx avx2 fma

processor\t: 1
vendor_id\t: GenuineIntel
"""
ARM_CPUINFO = """processor\t: 0
BogoMIPS\t: 50.00
Features\t: fp asimd sve sve2
CPU implementer\t: 0x41
CPU part\t: 0xd40
"""


def test_the_cpu_id_tells_apart_cpus_that_share_a_model_name():
    """XLA-CPU's code (and so a learned figure) follows the CPU's generation and vector width, which
    the model name "AMD EPYC" does not tell: the record names family, model and instruction set, from
    the first processor's block, and a resumed run from another one lists it among its differences."""
    assert R.cpu_id(X86_CPUINFO) == "AuthenticAMD family 25 model 1, avx2"
    avx512 = X86_CPUINFO.replace("fma", "fma avx512f avx512bw")
    assert R.cpu_id(avx512) == "AuthenticAMD family 25 model 1, avx512"
    assert R.cpu_id(ARM_CPUINFO) == "Arm implementer 0x41 part 0xd40, sve"
    assert R.cpu_id(ARM_CPUINFO.replace(" sve sve2", "")) == "Arm implementer 0x41 part 0xd40, neon"
    assert R.cpu_id("") == ""
    now = R.software()
    assert now["cpu_id"] == R.cpu_id()
    other = {**now, "cpu_id": "AuthenticAMD family 23 model 49, avx2"}
    assert R.software_differences(other) == [f"cpu_id: AuthenticAMD family 23 model 49, avx2 -> {now['cpu_id']}"]


def test_a_newer_format_version_is_refused_with_a_clear_line(tmp_path):
    path = R.save_checkpoint(tmp_path / "c.jfc", STATE, {})
    _with_header(path, version=99)
    with pytest.raises(R.CheckpointError, match="format version 99.*reads versions up to 2: upgrade jaxfrenet"):
        R.load_checkpoint(path, STATE)
    _with_header(path, version="1")
    with pytest.raises(R.CheckpointError, match="no format version"):
        R.load_checkpoint(path, STATE)


def test_mostly_filled_arrays_are_stored_small_and_read_back_bit_for_bit(tmp_path):
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((3, 1001, 211)).astype(np.float16)      # a replay's rows: -1 marks an empty region
    obs[rng.random(obs.shape) < 0.6] = -1.0
    obs.reshape(-1)[:5] = [np.nan, -0.0, 0.0, np.inf, -np.inf]
    signed = np.where(rng.random(300_000) < 0.7, np.float32(0.0), rng.standard_normal(300_000).astype(np.float32))
    signed[::7] = -0.0                                                 # -0.0 is not the fill 0.0
    ints = np.where(rng.random(400_000) < 0.5, 7, rng.integers(-9, 9, 400_000)).astype(np.int32)
    dense = rng.standard_normal(300_000).astype(np.float32)            # no value fills it: stored as is
    state = {"obs": obs, "signed": signed, "ints": ints, "dense": dense, "flags": rng.random(2_000_000) < 0.9,
             "all_fill": np.full(600_000, -1.0, np.float16), "key": jax.random.key(5)}
    path = R.save_checkpoint(tmp_path / "c.jfc", state, {})
    back, _ = R.load_checkpoint(path, state)
    for name in ("obs", "signed", "ints", "dense", "flags", "all_fill"):
        a, b = np.asarray(state[name]), np.asarray(back[name])
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes(), name                       # bits, so NaN and -0.0 count
    assert np.array_equal(jax.random.key_data(back["key"]), jax.random.key_data(state["key"]))
    header, _ = R._read(path)
    fills = {name: spec["fill"] for name, spec in zip(sorted(state), header["leaves"])}
    assert fills["obs"] == int(np.float16(-1.0).view(np.uint16)) and fills["signed"] == 0 and fills["ints"] == 7
    assert fills["dense"] is None and fills["flags"] is None and fills["key"] is None
    full = sum(np.asarray(v).nbytes for k, v in state.items() if k != "key")
    assert path.stat().st_size < full - 0.55 * obs.nbytes - 0.6 * signed.nbytes
    assert [a.tobytes() for a in R.read_arrays(path)][0] == np.asarray(state["all_fill"]).tobytes()


def test_two_writers_of_one_file_never_fail_and_leave_a_complete_file(tmp_path):
    path, errors = tmp_path / "shared.json", []

    def write(tag):
        for i in range(100):
            try:
                R.atomic_write(path, json.dumps({"tag": tag, "i": i, "pad": "x" * 4096}))
            except Exception as e:        # any failure is the finding
                errors.append(e)

    threads = [threading.Thread(target=write, args=(t,)) for t in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[:3]
    assert json.loads(path.read_text())["i"] == 99
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("text, message", [
    (None, "is not a run directory"), ("", "an empty or foreign file"),
    ("42\n", "not valid YAML: Invalid loaded object type: int"),
    ("algo_name: ppo\nenv: {preset: paper}\nnot_a_key: 1\n", "does not fit this version's schema"),
    ("algo_name: [unclosed\n", "is not valid YAML"),
])
def test_a_bad_saved_config_is_named_when_an_agent_is_loaded(tmp_path, text, message):
    if text is not None:
        (tmp_path / "config.yaml").write_text(text)
    with pytest.raises(C.ConfigError, match=message):
        R.load_agent(tmp_path)


# The writer of the fault-injection test: it resumes from the run dir as `train resume=` does (the run-dir
# lock, which removes stale temporaries, then latest_checkpoint and load_checkpoint with a template), then
# writes checkpoint k = _state(k) and rotates the periodic ones as train's checkpoint() does, forever,
# printing "saved k" once checkpoint k and the rotation are complete.
_WRITER = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np
    from jaxfrenet import runs as R
    from jaxfrenet.training.safety import RunDirLock
    sys.path.insert(0, sys.argv[2])
    from test_runs import _state, _assert_is_state

    run_dir, keep = Path(sys.argv[1]), 2
    sys.stdin.readline()              # started ahead of its turn (imports done): wait for the previous kill
    stale = len(list(run_dir.glob("checkpoints/*.tmp")))
    with RunDirLock(run_dir):
        left = len(list(run_dir.glob("checkpoints/*.tmp")))
        k, path = 0, R.latest_checkpoint(run_dir)
        if path is not None:
            state, meta = R.load_checkpoint(path, _state(0))
            _assert_is_state(state, meta["chunk"])
            k = meta["chunk"] + 1
        print("ready", k, stale, left, flush=True)
        while True:
            state = _state(k)
            R.save_checkpoint(run_dir / "checkpoints" / f"ckpt-{k:06d}.jfc", state, {"chunk": k})
            for old in R.list_checkpoints(run_dir)[:-keep]:
                old.unlink(missing_ok=True)
            R.save_checkpoint(run_dir / "checkpoints" / "best.jfc", state, {"chunk": k})
            print("saved", k, flush=True)
            k += 1
""")


def _state(k: int):
    """Checkpoint k of the fault-injection test: a runner-state-like pytree of about 4 MB, a function of k."""
    return {"params": {"w": np.arange(1 << 20, dtype=np.float32) * np.float32(1e-3) + np.float32(k),
                       "b": np.full((64,), k, np.int32)},
            "key": jax.random.split(jax.random.key(k), 4), "step": np.int32(k), "done": np.arange(8) < k % 8}


def _assert_is_state(state, k: int):
    """``state`` is bit-identical to ``_state(k)``."""
    want = _state(k)
    assert jax.tree.structure(state) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(want)):
        if jax.dtypes.issubdtype(b.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("tries", [3, pytest.param(20, marks=pytest.mark.slow)])
def test_a_checkpoint_writer_killed_at_random_points_loses_nothing_beyond_its_last_checkpoint(tmp_path, tries):
    rng = random.Random(27)                        # the kill delays are reproducible
    run_dir, last_saved, stale = tmp_path / "run", -1, 0
    spawn = lambda: subprocess.Popen([sys.executable, "-c", _WRITER, str(run_dir), str(Path(__file__).parent)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    following = spawn()
    for t in range(tries):
        # Each writer imports while the one before it runs, and starts once that one is dead.
        proc, following = following, (spawn() if t + 1 < tries else None)
        proc.stdin.write("go\n")
        proc.stdin.flush()
        ready = proc.stdout.readline().split()
        assert ready[:1] == ["ready"], (ready, proc.stderr.read() if proc.poll() is not None else "")
        # The writer resumed from the last complete checkpoint and the killed writer's temporaries are gone.
        assert int(ready[1]) == last_saved + 1 and int(ready[3]) == 0, (t, ready, last_saved)
        stale += int(ready[2])
        lines = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout))
        reader.start()
        time.sleep(rng.uniform(0.0, 0.8))          # seconds: several ~4 MB writes, so kills land in every phase
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        reader.join()
        assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
        # A line the kill cut short (no newline) is not a report.
        saved = [int(ln.split()[1]) for ln in lines if ln.startswith("saved") and ln.endswith("\n")]
        last_saved = saved[-1] if saved else int(ready[1]) - 1
        # Resume as `train resume=` does: the newest periodic checkpoint, loaded with the template.  It is the
        # last one reported complete, or the one in flight if the kill came after its rename.
        path = R.latest_checkpoint(run_dir)
        assert path is not None or last_saved < 0
        if path is not None:
            state, meta = R.load_checkpoint(path, _state(0))
            assert meta["chunk"] in (last_saved, last_saved + 1), (t, path, last_saved)
            _assert_is_state(state, meta["chunk"])
            last_saved = meta["chunk"]
        best = run_dir / "checkpoints" / "best.jfc"
        if best.exists():
            state, meta = R.load_checkpoint(best, _state(0))
            assert meta["chunk"] <= last_saved     # a separate file: it may lag when kills land between the two
            _assert_is_state(state, meta["chunk"])
    print(f"{tries} kills, {stale} temporaries left by them, {last_saved + 1} checkpoints written")


# Run dirs written by earlier versions of jaxfrenet (tests/fixtures/runs/<algo>-<commit>): config.yaml and
# best.jfc as that version wrote them, plus obs.npy (a fixed batch of 8 observations) and actions.npy (that
# version's deterministic actions on them).  tests/fixtures/runs/README.md says how they were made.
FIXTURES = Path(__file__).parent / "fixtures" / "runs"

# Fields of today's schema that a fixture's config.yaml predates and that have no LEGACY_DEFAULTS entry,
# each reviewed: today's default does what the old version did.  A field added since, with neither a
# legacy default nor a place here, fails the test below.
_BEFORE_VALIDATION = {
    # The realism options: their defaults (ideal, no driver spread, no cut-ins) are the old environment.
    "env.realism", "env.tracking", "env.params.driver_spread", "env.params.cut_in_rate",
    "env.params.cut_in_gap_min", "env.params.cut_in_gap_max",
    # auto, today's default, searches all pairs without the realistic setting, as every earlier version did.
    "env.leader_search",
    # Without the validation set (LEGACY_TRAIN_DEFAULTS) neither is read; the watchdog changes no result.
    "select_by", "validations", "hang_after_s",
    # Off: the run trains in its own process, as then.
    "supervise",
    # PPO's option defaults to off, the old rollout.
    "algo.bootstrap_at_goal",
    # DDPG's: read only with a demonstrator or the state critic, which the legacy demo=none and
    # critic_input=observation turn off.
    "algo.bc_weight", "algo.demo_fraction", "algo.state_critic_hidden",
}
PREDATED_WITH_TODAYS_DEFAULT = {
    # Also before DDPG's critic_layer_norm and bootstrap_at_goal, which LEGACY_DEFAULTS turn off.
    "15c7e8b": _BEFORE_VALIDATION,
    "425d4b9": {"supervise", "env.leader_search"},     # supervise off, leader_search all_pairs (ideal): as then
    "8216f6c": _BEFORE_VALIDATION,
}


def _flat(tree, prefix="") -> dict:
    """A nested config container as ``{"a.b.c": leaf}``."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _flat(sub, f"{prefix}{key}.").items()}
    return {prefix[:-1]: list(tree) if isinstance(tree, tuple) else tree}     # a YAML list is a tuple field


@pytest.mark.parametrize("name", sorted(p.name for p in FIXTURES.iterdir() if p.is_dir()))
def test_a_run_dir_of_an_earlier_format_loads_with_its_config_and_acts_as_it_did(name):
    from omegaconf import OmegaConf

    run_dir = FIXTURES / name
    saved = _flat(OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml")))
    algo = saved["algo_name"]
    # An earlier version's flat algo.<encoder field> is algo.encoder.<field> today.
    encoder = {f.name for f in dataclasses.fields(EncoderConfig)}
    saved = {(f"algo.encoder.{k[5:]}" if k[5:] in encoder and k.startswith("algo.") else k): v
             for k, v in saved.items()}
    policy, env, params, cfg = R.load_agent(run_dir)
    now = _flat(OmegaConf.to_container(cfg))
    assert {k: now.get(k, "(missing)") for k in saved if now.get(k, "(missing)") != saved[k]} == {}
    legacy = {**{f"algo.{k}": v for k, v in C.LEGACY_DEFAULTS.get(algo, {}).items()}, **C.LEGACY_TRAIN_DEFAULTS}
    predated = set(now) - set(saved)
    assert {k: now[k] for k in predated & set(legacy) if now[k] != legacy[k]} == {}
    unreviewed = predated - set(legacy) - PREDATED_WITH_TODAYS_DEFAULT[name.rsplit("-", 1)[1]]
    assert not unreviewed, (f"{name}'s config.yaml predates {sorted(unreviewed)}: give each a LEGACY_DEFAULTS "
                            "entry, or list it in PREDATED_WITH_TODAYS_DEFAULT if today's default does what "
                            "the old version did")
    obs, want = np.load(run_dir / "obs.npy"), np.load(run_dir / "actions.npy")
    got = np.asarray(policy(None, jnp.asarray(obs), jax.random.key(0)))
    assert got.dtype == want.dtype and got.shape == want.shape
    # The same parameters through the same network. Not bit-for-bit: the fixture's actions were
    # computed on another CPU, and XLA-CPU compiles for the host's vector width, which can reorder a dot product's sums
    # (a few float32 ulps of these [-1, 1] actions); a wrong parameter or layer moves them by far more.
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_the_periodic_checkpoints_are_ckpt_and_a_chunk_number_in_order(tmp_path):
    d = tmp_path / "checkpoints"
    d.mkdir()
    for name in ("ckpt-000010.jfc", "ckpt-000002.jfc", "ckpt-final.jfc", "ckpt-.jfc", "best.jfc"):
        (d / name).write_bytes(b"")
    assert [p.name for p in R.list_checkpoints(tmp_path)] == ["ckpt-000002.jfc", "ckpt-000010.jfc"]
    assert R.latest_checkpoint(tmp_path).name == "ckpt-000010.jfc"
    assert R.list_checkpoints(tmp_path / "none") == [] and R.latest_checkpoint(tmp_path / "none") is None
