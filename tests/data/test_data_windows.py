"""Window indexing against direct numpy slicing; sampling; the on-device pool; bad input."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest
from _data_fakes import make_fake, tiny_config

from contactjax.config import DataConfig, RenderConfig
from contactjax.data import device, windows
from contactjax.data.shards import pool_from_record


def _np_record(config, n=4, bad=(), seed=0):
    rec = make_fake(bad)(jax.random.key(seed), config, n)
    return {k: np.asarray(v) for k, v in rec.items()}


def _reference(rec, n, t0, d: DataConfig, channels):
    """The window of trajectory n at t0 by plain slicing (float64 where exact)."""
    K, H, S = d.K, d.H, d.stride
    sl = slice(t0 - (K - 1) * S, t0 + H * S + 1, S)
    lab = slice(t0, t0 + H * S + 1, S)
    parts = []
    for ch in channels:
        if ch == "rgb":
            parts.append(rec["rgb"][n, sl] / 255.0)
        else:
            parts.append(rec["depth"][n, sl].astype(np.float64)[..., None])
    return {
        "frames": np.concatenate(parts, -1),
        "mask_m": rec["mask_m"][n, lab].astype(np.float64),
        "mask_e": rec["mask_e"][n, lab].astype(np.float64),
        "flow_m": rec["flow_m"][n, lab].astype(np.float64) * S,
        "flow_e": rec["flow_e"][n, lab].astype(np.float64) * S,
        "contact": rec["contact"][n, lab].astype(np.float64),
        "u": rec["ctrl"][n, t0:t0 + H * S].astype(np.float64),
    }


@pytest.mark.parametrize("K,H,S,channels", [(3, 2, 2, ("rgb", "depth")),
                                            (4, 3, 1, ("depth", "rgb")),
                                            (3, 1, 3, ("depth",))])
def test_gather_matches_numpy_slicing(K, H, S, channels):
    cfg = tiny_config(K=K, H=H, stride=S)
    rec = _np_record(cfg)
    pool = pool_from_record(rec, channels, cfg.sim.frame_dt)
    lo, hi = windows.start_range(cfg.data.n_frames, cfg.data)
    assert (lo, hi) == ((K - 1) * S, cfg.data.n_frames - 1 - H * S)
    traj = np.array([0, 3, 1, 2, 0])
    t0 = np.array([lo, hi, lo + 1, (lo + hi) // 2, hi])
    b = jax.jit(windows.gather_windows, static_argnums=3)(pool, traj, t0, cfg.data)
    assert b.frames.shape == (5, K + H, 8, 8, 3 * ("rgb" in channels) + ("depth" in channels))
    assert b.u.shape == (5, H * S, 5) and b.contact.shape == (5, H + 1)
    for f in windows.Batch._fields[:-1]:
        assert getattr(b, f).dtype == np.float32, f
    for i, (n, t) in enumerate(zip(traj, t0, strict=True)):
        ref = _reference(rec, n, t, cfg.data, channels)
        for f, v in ref.items():
            np.testing.assert_allclose(np.asarray(getattr(b, f))[i], v, rtol=1e-7, atol=0,
                                       err_msg=f)
    # The K inputs of window time i are frames[:, i:i+K], ending at frame t_i = t0 + i S.
    c = 3 if channels[0] == "rgb" else 0  # first channel of the second image type
    ch = channels.index("depth") * c if "depth" in channels else None
    for i in range(H + 1):
        t_i = t0[1] + i * S
        if ch is not None:
            np.testing.assert_array_equal(np.asarray(b.frames)[1, i + K - 1, ..., ch],
                                          rec["depth"][3, t_i].astype(np.float32))
            np.testing.assert_array_equal(np.asarray(b.frames)[1, i, ..., ch],
                                          rec["depth"][3, t_i - (K - 1) * S].astype(np.float32))
    assert float(b.dt) == np.float32(cfg.sim.frame_dt)


def test_sample_batch_only_valid_windows_of_usable_trajectories():
    cfg = tiny_config(batch_size=512)
    rec = _np_record(cfg, n=4, bad=(1,))
    pool = jax.device_put(pool_from_record(rec, cfg.render.channels, cfg.sim.frame_dt))
    traj, t0 = jax.jit(windows.sample_indices, static_argnums=2)(pool, jax.random.key(3),
                                                                 cfg.data)
    traj, t0 = np.asarray(traj), np.asarray(t0)
    lo, hi = windows.start_range(cfg.data.n_frames, cfg.data)
    assert set(traj.tolist()) == {0, 2, 3}  # trajectory 1 is flagged: never drawn
    assert t0.min() == lo and t0.max() == hi  # both ends reachable, nothing outside
    b = jax.jit(windows.sample_batch, static_argnums=2)(pool, jax.random.key(3), cfg.data)
    ref = windows.gather_windows(pool, traj, t0, cfg.data)
    for f in windows.Batch._fields:
        np.testing.assert_array_equal(np.asarray(getattr(b, f)), np.asarray(getattr(ref, f)))
    counts = windows.pool_counts(pool)
    assert counts["n_traj"] == 4 and counts["n_ok"] == 3 and counts["n_excluded"] == 1


def test_all_windows_enumerates_each_valid_start_once():
    cfg = tiny_config()
    traj, t0 = windows.all_windows(np.array([True, False, True]), cfg.data.n_frames, cfg.data)
    lo, hi = windows.start_range(cfg.data.n_frames, cfg.data)
    pairs = set(zip(traj.tolist(), t0.tolist(), strict=True))
    assert pairs == {(n, t) for n in (0, 2) for t in range(lo, hi + 1)}
    assert len(pairs) == traj.size


def test_make_pool_chunks_keys_traced_equals_eager():
    cfg = tiny_config(n_traj=5, shard_traj=2)  # 3 chunks, the last one cut to 1 trajectory
    fake = make_fake()
    key = jax.random.key(7)
    eager = device.make_pool(key, cfg, make_record=fake, report=False)
    traced = jax.jit(lambda k: device.make_pool(k, cfg, make_record=fake, report=False))(key)
    assert eager.n_traj == 5
    for c in range(3):
        want = fake(jax.random.fold_in(key, c), cfg, 2)
        got = np.asarray(eager.mask_e)[2 * c:2 * c + 2]
        np.testing.assert_array_equal(got, np.asarray(want["mask_e"])[:got.shape[0]])
    for f in ("rgb", "depth", "mask_m", "flow_e", "ctrl", "contact", "ok", "visible"):
        np.testing.assert_array_equal(np.asarray(getattr(eager, f)),
                                      np.asarray(getattr(traced, f)), err_msg=f)


def test_make_pools_train_eval_independent_and_excluded_counted():
    cfg = tiny_config(n_traj=4, eval_traj=2, shard_traj=2)
    fake = make_fake(bad=(0,))
    with pytest.warns(UserWarning, match=r"2 of 4 trajectories are flagged"):
        train = device.make_pool(device.split_keys(jax.random.key(0))[0], cfg,
                                 make_record=fake)
    assert device.check_pool(train)["n_excluded"] == 2
    ev = device.make_pool(device.split_keys(jax.random.key(0))[1], cfg, 2, make_record=fake,
                          report=False)
    assert not np.array_equal(np.asarray(train.ctrl[:2]), np.asarray(ev.ctrl))
    with pytest.raises(ValueError, match="all 2 trajectories are flagged"):
        device.check_pool(device.make_pool(jax.random.key(1), cfg, 2, report=False,
                                           make_record=make_fake(bad=(0, 1))))


def test_make_pool_warns_when_object_never_visible():
    cfg = tiny_config(n_traj=2)

    def warned(visible):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            device.make_pool(jax.random.key(0), cfg, make_record=make_fake(visible=visible))
        return [str(w.message) for w in caught if issubclass(w.category, UserWarning)]

    hidden = warned(False)
    assert any("visible in only 0.0% of the frames" in m for m in hidden), hidden
    assert not any("visible in only" in m for m in warned(True))


def test_config_bad_input_raises():
    with pytest.raises(ValueError, match=r"DataConfig\.K=2"):
        DataConfig(K=2)
    with pytest.raises(ValueError, match=r"RenderConfig\.width=7"):
        RenderConfig(width=7)
    with pytest.raises(ValueError, match=r"RenderConfig\.height=4"):
        RenderConfig(height=4)
    with pytest.raises(ValueError, match=r"RenderConfig\.channels=\('rgb', 'nir'\)"):
        RenderConfig(channels=("rgb", "nir"))
    with pytest.raises(ValueError, match=r"DataConfig\.n_frames=8 .* = 9"):
        DataConfig(n_frames=8, K=3, H=2, stride=2)
    with pytest.raises(ValueError, match=r"DataConfig\.eval_traj=-1"):
        DataConfig(eval_traj=-1)


def test_gather_and_make_pool_bad_input_raise():
    cfg = tiny_config()
    rec = _np_record(cfg, n=2)
    pool = pool_from_record(rec, ("depth",), cfg.sim.frame_dt)
    with pytest.raises(ValueError, match=r"traj, t0: expected two \[B\] arrays"):
        windows.gather_windows(pool, np.zeros((2, 2), int), np.zeros((2, 2), int), cfg)
    with pytest.raises(ValueError, match=r"needs 'rgb'"):
        windows.gather_windows(pool.replace(channels=("rgb",)), np.zeros(1, int),
                               np.full(1, 4), cfg)
    with pytest.raises(TypeError, match="expected a contactjax.data.Pool"):
        windows.gather_windows(rec, np.zeros(1, int), np.full(1, 4), cfg)
    with pytest.raises(ValueError, match=r"n_frames=5: a window needs"):
        windows.start_range(5, cfg.data)
    with pytest.raises(TypeError, match="expected a Config or DataConfig"):
        windows.sample_batch(pool, jax.random.key(0), {"K": 3})
    with pytest.raises(ValueError, match=r"n_traj=0 is invalid"):
        device.make_pool(jax.random.key(0), cfg, 0)
    with pytest.raises(TypeError, match="expected a contactjax.config.Config"):
        device.make_pool(jax.random.key(0), cfg.data)
