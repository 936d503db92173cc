"""The shared report plumbing (contactjax._figures): GIFs and PNGs written whole, read back."""

import imageio.v3 as iio
import numpy as np
import pytest

from contactjax._figures import pyplot, save_png, write_gif


def test_gif_frames_scale_and_timing_read_back(tmp_path):
    frames = np.stack([np.full((6, 18, 3), 60 * k, np.uint8) for k in range(3)])
    frames[:, 2, 3] = (255, 0, 40)
    path = write_gif(tmp_path / "g" / "a.gif", frames, frame_ms=120, scale=2)
    back = iio.imread(path, index=None)
    assert back.shape[:3] == (3, 12, 36)
    np.testing.assert_array_equal(back[1, :, :, :3], frames[1].repeat(2, 0).repeat(2, 1))
    assert iio.immeta(path, index=0)["duration"] == 120
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.gif"]  # no temporary left


@pytest.mark.parametrize("frames, kw, match", [
    (np.zeros((2, 4, 4), np.uint8), {}, r"frames: expected \[T, H, W, 3\] uint8, got \[2, 4, 4\]"),
    (np.zeros((2, 4, 4, 3)), {}, "got \\[2, 4, 4, 3\\] float64"),
    (np.zeros((2, 4, 4, 3), np.uint8), {"frame_ms": 0}, "frame_ms: expected > 0, got 0"),
    (np.zeros((2, 4, 4, 3), np.uint8), {"scale": 0}, "scale: expected an int >= 1, got 0"),
])
def test_gif_rejects_bad_input(tmp_path, frames, kw, match):
    with pytest.raises(ValueError, match=match):
        write_gif(tmp_path / "a.gif", frames, **{"frame_ms": 100, **kw})
    assert not list(tmp_path.iterdir())


def test_png_is_written_and_the_figure_closed(tmp_path):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [1, 0])
    path = save_png(fig, tmp_path / "p" / "f.png", dpi=50)
    assert iio.imread(path).shape[:2] == (50, 100)
    assert not plt.fignum_exists(fig.number)
