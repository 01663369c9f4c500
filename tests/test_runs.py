"""Run-directory files: checkpoint format versions, the software record, concurrent writers."""
import json
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet import config as C
from jaxfrenet import runs as R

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


def test_a_newer_format_version_is_refused_with_a_clear_line(tmp_path):
    path = R.save_checkpoint(tmp_path / "c.jfc", STATE, {})
    _with_header(path, version=99)
    with pytest.raises(R.CheckpointError, match="format version 99.*reads versions up to 1: upgrade jaxfrenet"):
        R.load_checkpoint(path, STATE)
    _with_header(path, version="1")
    with pytest.raises(R.CheckpointError, match="no format version"):
        R.load_checkpoint(path, STATE)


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
