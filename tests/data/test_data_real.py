"""The real sim + render chunk program end to end (one tiny compile): disk == device, previews."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from PIL import Image

from contactjax.config import Config, DataConfig, RenderConfig
from contactjax.data import device, generate, shards, windows
from contactjax.data.preview import flow_to_rgb

CFG = Config(data=DataConfig(n_traj=2, n_frames=12, K=3, H=2, stride=2, batch_size=4,
                             shard_traj=2, eval_traj=1),
             render=RenderConfig(width=16, height=16, chunk=64))


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    out = tmp_path_factory.mktemp("real")
    manifest = generate.generate_dataset(CFG, out, preview=True, progress=False)
    return out, manifest


def test_real_dataset_equals_device_pool(real):
    out, manifest = real
    assert manifest["complete"] and len(manifest["shards"]) == 2
    ds = shards.open_dataset(out, CFG)
    rec = ds.read(0)
    assert rec["rgb"].shape == (2, 12, 16, 16, 3) and rec["rgb"].dtype == np.uint8
    assert rec["qpos"].shape[:2] == (2, 12) and rec["xquat"].shape[-1] == 4
    np.testing.assert_allclose(rec["time"][0], np.arange(12) * CFG.sim.frame_dt, rtol=1e-6)
    # Flow is stored per frame interval and is zero outside the masks.
    assert np.all(rec["flow_e"][rec["mask_e"] == 0] == 0)
    assert np.abs(rec["flow_m"]).max() > 0
    train_pool, eval_pool = device.make_pools(jax.random.key(CFG.data.seed), CFG)
    disk_pool = ds.to_pool()
    for f in ("rgb", "depth", "mask_m", "mask_e", "flow_m", "flow_e", "contact", "ctrl",
              "status", "visible"):
        np.testing.assert_array_equal(np.asarray(getattr(train_pool, f)),
                                      np.asarray(getattr(disk_pool, f)), err_msg=f)
    ev = shards.open_dataset(out, CFG, "eval").to_pool()
    np.testing.assert_array_equal(np.asarray(eval_pool.rgb), ev.rgb)
    assert not np.array_equal(ev.rgb, disk_pool.rgb[:1])  # held-out trajectories differ
    # A sampled device batch equals the reader's windows at the same indices.
    traj, t0 = windows.sample_indices(train_pool, jax.random.key(1), CFG)
    b = jax.jit(windows.gather_windows, static_argnums=3)(train_pool, traj, t0, CFG)
    r = ds.windows(np.asarray(traj), np.asarray(t0))
    for f in windows.Batch._fields:
        np.testing.assert_array_equal(np.asarray(getattr(b, f)), getattr(r, f), err_msg=f)
    # The window labels are the trajectory's at t_i = t0 + i S; rgb in [0, 1]; depth > 0.
    n, t = int(traj[0]), int(t0[0])
    np.testing.assert_array_equal(np.asarray(b.contact[0]), rec["contact"][n, t:t + 5:2])
    assert 0.0 <= float(b.frames[..., :3].min()) and float(b.frames[..., :3].max()) <= 1.0
    assert float(b.frames[..., 3].max()) > 0.1


def test_previews_are_valid_images(real):
    out, manifest = real
    png = Image.open(out / "preview.png")
    png.verify()
    png = Image.open(out / "preview.png")
    assert png.format == "PNG" and png.size[0] > 400 and png.size[1] > 300
    gif = Image.open(out / "preview.gif")
    assert gif.format == "GIF" and gif.n_frames == CFG.data.n_frames
    # six 16 px panels, 2 px separators, scale 3
    assert gif.size == (3 * (6 * 16 + 5 * 2), 3 * 16)
    assert manifest["preview"]["png"].endswith("preview.png")


def test_flow_colour_wheel():
    # hue = direction: +u red, +v (down in the image) green-yellow side, -u cyan; value = |f|.
    f = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.5, 0.0], [0.0, 0.0]])
    rgb = flow_to_rgb(f, max_mag=1.0).astype(int)
    np.testing.assert_array_equal(rgb[0], [255, 0, 0])
    np.testing.assert_array_equal(rgb[2], [0, 255, 255])
    assert rgb[1, 1] == 255 and rgb[1, 2] == 0  # hue 1/4: chartreuse (r = 127, g = 255)
    np.testing.assert_array_equal(rgb[3], [128, 0, 0])
    np.testing.assert_array_equal(rgb[4], [0, 0, 0])
