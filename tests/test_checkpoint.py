"""Checkpointer: bit-identical roundtrip, max_to_keep, corruption fallback, NaN, shape errors."""

import json
import logging

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dexjax import checkpoint


@flax.struct.dataclass
class Inner:
    params: dict
    opt_state: optax.OptState
    key: jax.Array


@flax.struct.dataclass
class State:
    inner: Inner
    buffer: dict
    step: jax.Array
    raw_key: jax.Array
    typed_key: jax.Array
    name: str = flax.struct.field(pytree_node=False, default="sac")


CONFIG = json.dumps({"train": {"seed": 0}})


def make_state(seed: int = 0) -> State:
    key = jax.random.PRNGKey(seed)
    k1, k2, k3 = jax.random.split(key, 3)
    params = {"w": jax.random.normal(k1, (3, 4)), "b": jnp.zeros(4, jnp.bfloat16)}
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, opt_state = opt.update(grads, opt_state, params)  # non-trivial mu/nu/count
    return State(
        inner=Inner(params=params, opt_state=opt_state, key=k2),
        buffer={"obs": jax.random.uniform(k3, (8, 2)), "ptr": jnp.int32(5),
                "full": jnp.bool_(False)},
        step=jnp.int32(7 + seed),
        raw_key=jax.random.PRNGKey(seed + 1),
        typed_key=jax.random.key(seed + 2),
    )


def _bytes(x):
    return np.asarray(x).reshape(-1).view(np.uint8)


def assert_identical(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(_bytes(x), _bytes(y))


def zeros_like_state(state):
    """A restore target with the right structure and different values."""
    return jax.tree.map(lambda x: x if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
                        else jnp.zeros_like(x), state)


def test_roundtrip_bit_identical(tmp_path):
    state = make_state()
    mgr = checkpoint.Checkpointer(tmp_path / "ckpt")
    mgr.save(10, state, CONFIG, extra={"history_len": 3})
    # A fresh manager (as on resume) sees the step and restores it exactly.
    mgr2 = checkpoint.Checkpointer(tmp_path / "ckpt")
    assert mgr2.latest_step() == 10 and mgr2.all_steps() == [10]
    restored, config_json, extra = mgr2.restore(zeros_like_state(make_state(seed=1)))
    assert_identical(restored, state)
    assert restored.name == "sac"
    assert config_json == CONFIG and extra == {"history_len": 3}
    assert jax.dtypes.issubdtype(restored.typed_key.dtype, jax.dtypes.prng_key)
    assert restored.raw_key.dtype == jnp.uint32
    # Restoring leaves the files as written (the manifest still verifies).
    mgr2.verify(10)


def test_max_to_keep_and_explicit_step(tmp_path):
    mgr = checkpoint.Checkpointer(tmp_path, max_to_keep=2)
    for s in (1, 2, 3):
        mgr.save(s, make_state(seed=s), CONFIG, extra={"s": s})
    assert mgr.all_steps() == [2, 3]
    state, _, extra = mgr.restore(make_state(), step=2)
    assert extra == {"s": 2}
    assert_identical(state, make_state(seed=2))
    with pytest.raises(FileNotFoundError, match="step 1"):
        mgr.restore(make_state(), step=1)


def _corrupt(step_dir, how):
    files = sorted(p for p in step_dir.rglob("*") if p.is_file()
                   and p.name != checkpoint.MANIFEST_NAME and "/state/" in str(p)
                   and p.stat().st_size > 0)
    victim = files[-1]
    if how == "truncate":
        victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    elif how == "delete":
        victim.unlink()
    else:  # same size, one byte flipped: orbax alone may not notice
        data = bytearray(victim.read_bytes())
        data[-1] ^= 0xFF
        victim.write_bytes(bytes(data))
    return victim


@pytest.mark.parametrize("how", ["truncate", "delete", "flip"])
def test_corrupt_latest_falls_back(tmp_path, caplog, how):
    mgr = checkpoint.Checkpointer(tmp_path, max_to_keep=3)
    mgr.save(1, make_state(seed=1), CONFIG, extra={"s": 1})
    mgr.save(2, make_state(seed=2), CONFIG, extra={"s": 2})
    victim = _corrupt(mgr.step_dir(2), how)
    with pytest.raises(checkpoint.CheckpointCorruptError, match="step 2") as err:
        mgr.restore(make_state(), step=2)
    assert str(victim) in str(err.value)
    with caplog.at_level(logging.WARNING, logger="dexjax.checkpoint"):
        state, _, extra = mgr.restore(make_state())
    assert extra == {"s": 1}
    assert_identical(state, make_state(seed=1))
    assert "step 2 is corrupt" in caplog.text
    # Saving the same step again (a resume re-reaching it) replaces the corrupt one.
    mgr.save(2, make_state(seed=2), CONFIG, extra={"s": 2})
    assert mgr.restore(make_state())[2] == {"s": 2}


def test_missing_manifest_is_corrupt(tmp_path):
    mgr = checkpoint.Checkpointer(tmp_path)
    mgr.save(1, make_state(), CONFIG)
    (mgr.step_dir(1) / checkpoint.MANIFEST_NAME).unlink()
    with pytest.raises(FileNotFoundError, match="no manifest"):
        mgr.restore(make_state())


def test_nan_refused_naming_leaf(tmp_path):
    state = make_state()
    bad = state.replace(inner=state.inner.replace(
        params={**state.inner.params, "w": state.inner.params["w"].at[1, 2].set(jnp.nan)}))
    mgr = checkpoint.Checkpointer(tmp_path)
    with pytest.raises(ValueError, match=r"inner\.params\['w'\]"):
        mgr.save(1, bad, CONFIG)
    assert mgr.all_steps() == []


def test_structure_mismatch_is_clear(tmp_path):
    mgr = checkpoint.Checkpointer(tmp_path)
    mgr.save(1, make_state(), CONFIG)
    state = make_state()
    wrong_shape = state.replace(buffer={**state.buffer, "obs": jnp.zeros((9, 2))})
    with pytest.raises(checkpoint.CheckpointStructureError, match=r"buffer\['obs'\].*\[8, 2\]"):
        mgr.restore(wrong_shape)
    missing = state.replace(buffer={"obs": state.buffer["obs"], "ptr": state.buffer["ptr"]})
    with pytest.raises(checkpoint.CheckpointStructureError, match=r"buffer\['full'\]"):
        mgr.restore(missing)


def test_orbax_read_error_also_falls_back(tmp_path):
    """Files that match the manifest but that orbax cannot read still count as corrupt."""
    mgr = checkpoint.Checkpointer(tmp_path)
    mgr.save(1, make_state(seed=1), CONFIG, extra={"s": 1})
    mgr.save(2, make_state(seed=2), CONFIG, extra={"s": 2})
    for f in (mgr.step_dir(2) / "state").rglob("d/*"):  # ocdbt data files: orbax reads these
        f.write_bytes(f.read_bytes()[:10])
    mgr._write_manifest(2)  # the manifest now agrees with the damaged files
    assert mgr.restore(make_state())[2] == {"s": 1}
    with pytest.raises(checkpoint.CheckpointCorruptError, match="step 2"):
        mgr.restore(make_state(), step=2)
