"""Exported policies: the artifact runs without jaxfrenet and acts as the trained policy does.

The end-to-end training tests (``test_train.py``) call :func:`check_export` on the run
each of them trains; the command line's bad input is checked here.
"""
import json
import subprocess
import sys

import jax
import numpy as np

from jaxfrenet import runs as R
from jaxfrenet.export import export_policy, main

# Runs in a fresh interpreter where importing jaxfrenet (or flax) fails: jax, numpy and
# flatbuffers are all the artifact needs.
_RUN_WITHOUT_JAXFRENET = """
import sys
sys.modules["jaxfrenet"] = None
sys.modules["flax"] = None
import jax, numpy as np
policy = jax.export.deserialize(bytearray(open(sys.argv[1], "rb").read()))
obs = np.load(sys.argv[2])
np.save(sys.argv[3], np.asarray(policy.call(obs)))
np.save(sys.argv[4], np.asarray(policy.call(obs[:1])))
assert not any(m == "jaxfrenet" or m.startswith("jaxfrenet.") for m in sys.modules if sys.modules[m])
"""


def check_export(run_dir, tmp_path):
    """Exports ``run_dir``'s best policy and runs it in a jaxfrenet-free process on 5 observations."""
    path = export_policy(run_dir, tmp_path / "export")
    spec = json.loads(path.with_name("policy.json").read_text())
    policy, env, params, _ = R.load_agent(run_dir)
    obs, state = jax.jit(lambda k, p: env.reset_batch(k, p, 5))(jax.random.key(0), params)
    want = np.asarray(policy(state, obs, jax.random.key(0)))
    assert spec["observation"]["shape"] == list(env.observation_shape)
    assert spec["action"]["shape"] == list(env.action_shape) and spec["checkpoint"] == "best.jfc"
    files = [tmp_path / f for f in ("obs.npy", "actions.npy", "one.npy")]
    np.save(files[0], np.asarray(obs))
    out = subprocess.run([sys.executable, "-c", _RUN_WITHOUT_JAXFRENET, str(path), *map(str, files)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got, one = np.load(files[1]), np.load(files[2])
    assert got.shape == want.shape and one.shape == want[:1].shape          # any batch size
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(one, want[:1], rtol=1e-5, atol=1e-6)


def test_bad_export_input_names_the_problem(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    assert "is not a run directory" in capsys.readouterr().err
    assert main(["which=best"]) == 2
    assert "give the run directory first" in capsys.readouterr().err
    assert main([str(tmp_path), "wich=last"]) == 2
    assert "did you mean which" in capsys.readouterr().err
    assert main([str(tmp_path), "seed_index=one"]) == 2
    assert "expected int" in capsys.readouterr().err
