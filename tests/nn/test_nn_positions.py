"""CoordChannels, SpatialSoftmax and SpatialBroadcast against float64 numpy references written
here, finite differences for the learnt temperature, and their errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from contactjax.nn import layers as L

RNG = np.random.default_rng(5)


def _np_axis(n):
    """Pixel centres of one axis: -1 + 2 j / (n - 1); 0 for one pixel."""
    return np.array([0.0]) if n == 1 else np.array([-1.0 + 2.0 * j / (n - 1) for j in range(n)])


def _np_spatial_softmax(x, temperature):
    """[B, H, W, C] float64 -> [B, C, 2], one map at a time with explicit sums."""
    b, h, w, c = x.shape
    xs, ys = _np_axis(w), _np_axis(h)
    out = np.zeros((b, c, 2))
    for n in range(b):
        for k in range(c):
            a = x[n, :, :, k] / temperature
            e = np.exp(a - a.max())
            p = e / e.sum()
            out[n, k, 0] = sum(p[i, j] * xs[j] for i in range(h) for j in range(w))
            out[n, k, 1] = sum(p[i, j] * ys[i] for i in range(h) for j in range(w))
    return out


@pytest.mark.parametrize("hw", [(1, 1), (1, 4), (5, 3), (4, 4)])
def test_coordinate_grid_and_coord_channels_match_numpy(hw):
    h, w = hw
    grid = np.asarray(L.coordinate_grid(h, w), np.float64)
    assert grid.shape == (h, w, 2)
    for i in range(h):
        for j in range(w):
            np.testing.assert_allclose(grid[i, j], [_np_axis(w)[j], _np_axis(h)[i]], atol=1e-7)
    x = RNG.normal(size=(2, h, w, 3)).astype(np.float32)
    layer = L.CoordChannels()
    out_shape, params = layer.init(jax.random.key(0), (-1, h, w, 3))
    y = np.asarray(layer.apply(params, jnp.asarray(x)))
    assert out_shape == (-1, h, w, 5) and params == {} and y.shape == (2, h, w, 5)
    np.testing.assert_array_equal(y[..., :3], x)  # the input is kept as it is, first
    for n in range(2):
        np.testing.assert_allclose(y[n, ..., 3:], grid, atol=0)


def test_coordinate_grid_ends_at_plus_minus_one():
    g = np.asarray(L.coordinate_grid(3, 7))
    assert g[0, 0].tolist() == [-1.0, -1.0] and g[-1, -1].tolist() == [1.0, 1.0]
    assert g[0, -1].tolist() == [1.0, -1.0]  # x grows along the width, y down the height


@pytest.mark.parametrize("temperature", [1.0, 0.3])
def test_spatial_softmax_matches_float64_numpy(temperature):
    x = RNG.normal(size=(2, 5, 7, 3)) * 3.0
    layer = L.SpatialSoftmax(temperature)
    out_shape, params = layer.init(jax.random.key(0), (2, 5, 7, 3))
    assert out_shape == (2, 3, 2)
    assert set(params) == {"log_temperature"} and params["log_temperature"].shape == ()
    with enable_x64():
        p64 = {"log_temperature": jnp.asarray(params["log_temperature"], jnp.float64)}
        y = np.asarray(layer.apply(p64, jnp.asarray(x)))
        assert y.dtype == np.float64
        ref = _np_spatial_softmax(x, np.exp(np.float64(params["log_temperature"])))
        np.testing.assert_allclose(y, ref, rtol=1e-12, atol=1e-12)
    y32 = np.asarray(layer.apply(params, jnp.asarray(x, jnp.float32)))
    assert y32.dtype == np.float32
    np.testing.assert_allclose(y32, ref, atol=2e-6)


def test_spatial_softmax_fixed_temperature_and_a_peak():
    # A single bright pixel at low temperature puts the keypoint on that pixel's centre.
    x = np.zeros((1, 6, 9, 2), np.float32)
    x[0, 4, 2, 0] = 10.0
    x[0, 0, 8, 1] = 10.0
    layer = L.SpatialSoftmax(0.01, learn_temperature=False)
    _, params = layer.init(jax.random.key(0), (1, 6, 9, 2))
    assert params == {}
    y = np.asarray(layer.apply(params, jnp.asarray(x)))
    np.testing.assert_allclose(y[0, 0], [_np_axis(9)[2], _np_axis(6)[4]], atol=1e-6)
    np.testing.assert_allclose(y[0, 1], [1.0, -1.0], atol=1e-6)
    # a flat map's keypoint is the image centre
    np.testing.assert_allclose(layer.apply(params, jnp.zeros((1, 6, 9, 1))), 0.0, atol=1e-6)


def test_spatial_softmax_gradients_match_finite_differences():
    x = RNG.normal(size=(2, 4, 5, 3))
    layer = L.SpatialSoftmax(0.7)
    _, params = layer.init(jax.random.key(0), (2, 4, 5, 3))
    wts = RNG.normal(size=(2, 3, 2))
    with enable_x64():
        def f(log_t, xx):
            return jnp.sum(wts * layer.apply({"log_temperature": log_t}, xx))

        lt = jnp.asarray(params["log_temperature"], jnp.float64)
        xj = jnp.asarray(x)
        g_t, g_x = jax.grad(f, argnums=(0, 1))(lt, xj)
        eps = 1e-6
        fd_t = (f(lt + eps, xj) - f(lt - eps, xj)) / (2 * eps)
        np.testing.assert_allclose(g_t, fd_t, rtol=1e-7)
        d = jnp.asarray(RNG.normal(size=x.shape))
        fd_x = (f(lt, xj + eps * d) - f(lt, xj - eps * d)) / (2 * eps)
        np.testing.assert_allclose(jnp.sum(g_x * d), fd_x, rtol=1e-7)
        assert float(jnp.abs(g_t)) > 0


def test_spatial_broadcast_tiles():
    layer = L.SpatialBroadcast(3, 2)
    out_shape, params = layer.init(jax.random.key(0), (-1, 4))
    assert out_shape == (-1, 3, 2, 4) and params == {}
    z = RNG.normal(size=(2, 4)).astype(np.float32)
    y = np.asarray(layer.apply(params, jnp.asarray(z)))
    assert y.shape == (2, 3, 2, 4)
    for i in range(3):
        for j in range(2):
            np.testing.assert_array_equal(y[:, i, j], z)


def test_position_layer_errors():
    with pytest.raises(ValueError, match="coordinate_grid: height must be a positive int"):
        L.coordinate_grid(0, 3)
    with pytest.raises(ValueError, match="coordinate_grid: width must be a positive int"):
        L.coordinate_grid(3, 2.5)
    with pytest.raises(ValueError, match=r"CoordChannels: in_shape must have 4 axes"):
        L.CoordChannels().init(jax.random.key(0), (2, 3, 4))
    with pytest.raises(ValueError, match="SpatialSoftmax: temperature must be a finite number"):
        L.SpatialSoftmax(0.0)
    with pytest.raises(ValueError, match="SpatialSoftmax: temperature must be a finite number"):
        L.SpatialSoftmax(float("inf"))
    with pytest.raises(ValueError, match=r"SpatialSoftmax: in_shape must have 4 axes"):
        L.SpatialSoftmax().init(jax.random.key(0), (2, 8))
    with pytest.raises(ValueError, match="SpatialBroadcast: width must be a positive int"):
        L.SpatialBroadcast(2, 0)
    with pytest.raises(ValueError, match=r"SpatialBroadcast: in_shape must have 2 axes"):
        L.SpatialBroadcast(2, 2).init(jax.random.key(0), (2, 4, 4, 1))
