"""Checkpoint files: bit-exact round trips, atomic writes, corruption and template errors."""

import os

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from contactjax.nn import optim as O
from contactjax.nn import serialize as S

RNG = np.random.default_rng(0)


def _tree():
    bits = RNG.integers(0, 2 ** 16, size=(3, 5), dtype=np.uint16)
    return {
        "params": {"w": RNG.normal(size=(4, 3)).astype(np.float32),
                   "b": jnp.asarray(RNG.normal(size=(3,)), jnp.float32)},
        # every bfloat16 bit pattern, NaN payloads included, must survive
        "bf16": bits.view(ml_dtypes.bfloat16),
        "key": jax.random.key_data(jax.random.key(7)),
        "f64": RNG.normal(size=(2, 2)),
        "i8": np.arange(-4, 4, dtype=np.int8),
        "flags": np.array([True, False, True]),
        "scalar": np.float32(3.5),
        "empty": np.zeros((0, 3), np.float32),
        "seq": [np.arange(3, dtype=np.int32), (np.ones(2, np.float16),)],
    }


def _bits_equal(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_round_trip_is_bit_exact(tmp_path):
    tree = _tree()
    meta = {"step": 12, "config": {"lr": 1e-3, "name": "quick"}, "tags": ["a", "b"]}
    path = S.save(tmp_path / "ckpt.cjx", tree, meta)
    loaded, meta2 = S.load(path)
    assert meta2 == meta and S.load_metadata(path) == meta
    assert loaded["seq"][1][0].dtype == np.float16  # tuples come back as lists without template
    flat = dict(jax.tree_util.tree_leaves_with_path(tree))
    got = dict(jax.tree_util.tree_leaves_with_path(
        {**loaded, "seq": [loaded["seq"][0], tuple(loaded["seq"][1])]}))
    assert set(map(jax.tree_util.keystr, flat)) == set(map(jax.tree_util.keystr, got))
    for k, v in flat.items():
        assert _bits_equal(got[k], v), jax.tree_util.keystr(k)
    with_tpl, _ = S.load(path, template=tree)
    assert jax.tree_util.tree_structure(with_tpl) == jax.tree_util.tree_structure(tree)
    for a, b in zip(jax.tree_util.tree_leaves(with_tpl), jax.tree_util.tree_leaves(tree),
                    strict=True):
        assert _bits_equal(a, b)
    key = jax.random.wrap_key_data(jnp.asarray(with_tpl["key"]))
    np.testing.assert_array_equal(jax.random.normal(key, (3,)),
                                  jax.random.normal(jax.random.key(7), (3,)))


def test_optimizer_state_round_trips_with_template(tmp_path):
    params = {"w": jnp.ones((2, 3)), "b": jnp.zeros(3)}
    opt = O.adamw(1e-3)
    state = opt.init(params)
    state = opt.update(jax.tree_util.tree_map(jnp.ones_like, params), state, params)[1]
    S.save(tmp_path / "opt", {"params": params, "opt": state})
    loaded, _ = S.load(tmp_path / "opt", template={"params": params, "opt": state})
    assert isinstance(loaded["opt"], O.AdamState)
    assert isinstance(loaded["opt"].hparams, O.AdamHParams)
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(
            {"params": params, "opt": state}), strict=True):
        assert _bits_equal(a, b)
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    again, _ = S.load(tmp_path / "opt", template={"params": params, "opt": abstract})
    assert int(again["opt"].step) == 1


def test_failed_write_leaves_previous_checkpoint_intact(tmp_path, monkeypatch):
    path = tmp_path / "ckpt"
    S.save(path, {"w": np.arange(4.0)}, {"version": 1})
    before = path.read_bytes()

    def partial_then_fail(f, chunks):
        f.write(chunks[0])
        f.write(chunks[1][: len(chunks[1]) // 2])
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(S, "_write_all", partial_then_fail)
    with pytest.raises(OSError, match="disk full"):
        S.save(path, {"w": np.arange(1000.0)}, {"version": 2})
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["ckpt"]  # the temporary file was removed
    tree, meta = S.load(path)
    assert meta == {"version": 1} and _bits_equal(tree["w"], np.arange(4.0))


def test_corrupted_and_truncated_files_raise_naming_the_file(tmp_path):
    path = tmp_path / "model.ckpt"
    S.save(path, {"w": np.arange(64, dtype=np.float32)}, {"a": 1})
    raw = path.read_bytes()
    name = "model\\.ckpt"
    for i, bad in enumerate([
        raw[:-1], raw[: len(raw) // 2], raw[:10], b"",
        raw[:-40] + bytes([raw[-40] ^ 1]) + raw[-39:],  # a payload bit flipped
        raw[:30] + bytes([raw[30] ^ 4]) + raw[31:],  # a header bit flipped
        raw + b"\0",
    ]):
        path.write_bytes(bad)
        with pytest.raises(S.CheckpointError, match=name):
            S.load(path)
        assert i >= 0
    path.write_bytes(b"NOTACKPT" + raw[8:])
    with pytest.raises(S.CheckpointError, match=f"{name}.*magic"):
        S.load(path)
    with pytest.raises(FileNotFoundError):
        S.load(tmp_path / "missing")


def test_template_mismatch_names_the_leaf(tmp_path):
    tree = {"enc": {"w": np.ones((2, 3), np.float32), "b": np.zeros(3, np.float32)}}
    path = S.save(tmp_path / "c", tree)
    with pytest.raises(S.CheckpointError, match=r"\['enc'\]\['w'\] has shape \(2, 3\)"):
        S.load(path, {"enc": {"w": np.ones((3, 2), np.float32), "b": np.zeros(3, np.float32)}})
    with pytest.raises(S.CheckpointError, match=r"\['enc'\]\['b'\] has dtype float32.*bfloat16"):
        S.load(path, {"enc": {"w": np.ones((2, 3), np.float32),
                              "b": jnp.zeros(3, jnp.bfloat16)}})
    with pytest.raises(S.CheckpointError, match=r"template leaf \['enc'\]\['v'\] is missing"):
        S.load(path, {"enc": {"w": tree["enc"]["w"], "b": tree["enc"]["b"],
                              "v": np.zeros(1)}})
    with pytest.raises(S.CheckpointError, match=r"file leaf \['enc'\]\['w'\] is not in"):
        S.load(path, {"enc": {"b": tree["enc"]["b"]}})


def test_save_errors(tmp_path):
    with pytest.raises(TypeError, match="typed PRNG key"):
        S.save(tmp_path / "k", {"key": jax.random.key(0)})
    with pytest.raises(TypeError, match="JSON"):
        S.save(tmp_path / "m", {"w": np.ones(2)}, {"bad": object()})
    with pytest.raises(TypeError, match="JSON"):
        S.save(tmp_path / "m", {"w": np.ones(2)}, {"nan": float("nan")})
    with pytest.raises(TypeError, match="metadata must be a dict"):
        S.save(tmp_path / "m", {"w": np.ones(2)}, ["not", "a", "dict"])
    with pytest.raises(TypeError, match="not an array"):
        S.save(tmp_path / "m", {"w": "text"})
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
