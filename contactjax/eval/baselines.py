"""Classical system-identification baselines fitted in a trained model's latent space.

The three models below are fitted to the encoder's latent trajectories x(t_0..t_H) of training
windows and the recorded controls, then rolled out from x(t_0) alone under the recorded controls
of held-out windows, exactly like the learned latent ODE, so that they are compared on the same
metrics.

- **DMDc** (Proctor, Brunton & Kutz 2016, "Dynamic mode decomposition with control"; Schmid 2010
  for DMD): the discrete-time affine map x_{k+1} = A x_k + B u_k (+ b), fitted by (optionally
  rank-truncated or ridge-regularised) least squares on the stacked snapshots [X; U].
- **eDMDc** (Williams, Kevrekidis & Rowley 2015, "A data-driven approximation of the Koopman
  operator: extending dynamic mode decomposition"; with control as in Korda & Mezic 2018, "Linear
  predictors for nonlinear dynamical systems: Koopman operator meets model predictive control"):
  a dictionary psi(x) = [x, 1, polynomial monomials of degree 2..p or Gaussian RBFs], the linear
  lifted predictor z_{k+1} = A z_k + B u_k with z_0 = psi(x_0), read out by x = C z with C the
  projection onto the state coordinates the dictionary contains.
- **SINDYc** (Brunton, Proctor & Kutz 2016, "Discovering governing equations from data by sparse
  identification of nonlinear dynamical systems", PNAS, and "Sparse identification of nonlinear
  dynamics with control (SINDYc)", IFAC NOLCOS): dx/dt = Xi^T Theta(x, u), Theta the polynomial
  library of degree <= p in (x, u), Xi sparse by sequentially thresholded least squares (STLSQ).
  Continuous time (the default): derivatives from midpoint finite differences of the latent
  trajectory (second order at the interval midpoints), rolled out with classical RK4 (fixed step,
  the control held on each frame interval, as in the simulator). `time="discrete"` fits
  x_{k+1} - x_k instead.

Also **hold** (persistence, x(t) = x(t_0)): nothing is fitted; it is the error of predicting no
change, the floor any dynamics model must beat at short horizons (if a learned model does not,
its latents change faster than it can follow, or it is not trained).

Discrete-time models step once per window interval S * dt; their input u_k is the S controls held
in that interval, concatenated ([S * 5]): for a linear system under a zero-order hold this is the
exact discretisation. Fitting runs on the host in float64 numpy (a least-squares solve, not a hot
path); rollouts are pure jnp (`rollout_baseline` jit/vmap-able) in float32.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, NPArray
from contactjax.config import BASELINE_KINDS as KINDS


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class LatentBaseline:
    """A fitted baseline: arrays in `params` (pytree leaves), everything else static.

    Fields:
      kind: "hold" | "dmdc" | "edmdc" | "sindyc".
      params: dict of float32 arrays. hold: none. dmdc: A [D, D], B [D, M], b [D]. edmdc:
        A [L, L], B [L, M], mu_x [D], sd_x [D] and centers [R, D] (rbf); the lifted state's first
        D coordinates are the standardised state. sindyc: xi [F, D], mu [D + 5], sd [D + 5].
      dim: D, latent size. stride: S, frames per window interval. dt: seconds per frame.
      dictionary: "poly" | "rbf" (edmdc), degree: polynomial degree (edmdc poly, sindyc),
      rbf_width: Gaussian width in standardised units (edmdc rbf), time: "continuous" |
      "discrete" (sindyc), substeps: RK4 steps per frame interval (sindyc continuous).
    """

    params: dict[str, Array]
    kind: str = dataclasses.field(metadata=dict(static=True), default="dmdc")
    dim: int = dataclasses.field(metadata=dict(static=True), default=0)
    stride: int = dataclasses.field(metadata=dict(static=True), default=1)
    dt: float = dataclasses.field(metadata=dict(static=True), default=1.0)
    dictionary: str = dataclasses.field(metadata=dict(static=True), default="poly")
    degree: int = dataclasses.field(metadata=dict(static=True), default=2)
    rbf_width: float = dataclasses.field(metadata=dict(static=True), default=1.0)
    time: str = dataclasses.field(metadata=dict(static=True), default="continuous")
    substeps: int = dataclasses.field(metadata=dict(static=True), default=1)


# ---------------------------------------------------------------------------- data plumbing


def control_blocks(u: Array | NPArray, stride: int) -> Array | NPArray:
    """The controls of each window interval, concatenated.

    Args:
      u: [B, H*S, m] controls held on each frame interval.
      stride: S.

    Returns:
      [B, H, S*m]: block k holds u[:, k*S:(k+1)*S] flattened (frame-major).
    """
    b, n, m = u.shape
    if n % stride:
        raise ValueError(f"u: expected a frame count divisible by stride={stride}, got {n}")
    return u.reshape(b, n // stride, stride * m)


def _check_traj(x, u, stride: int) -> tuple[NPArray, NPArray]:
    x = np.asarray(x, np.float64)
    u = np.asarray(u, np.float64)
    if x.ndim != 3 or x.shape[1] < 2:
        raise ValueError(f"x: expected [N, H+1, D] with H >= 1, got shape {x.shape}")
    if u.ndim != 3 or u.shape[0] != x.shape[0] or u.shape[1] != (x.shape[1] - 1) * stride:
        raise ValueError(f"u: expected [N, H*S, m] = [{x.shape[0]}, {(x.shape[1] - 1) * stride}, "
                         f"m] for x of shape {x.shape} and stride {stride}, got {u.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        raise ValueError("x, u: expected finite values (the encoder produced NaN or inf)")
    return x, u


def _ridge_lstsq(phi: NPArray, y: NPArray, ridge: float) -> NPArray:
    """argmin_W ||phi W - y||^2 + ridge * ||W||^2 (ridge relative to phi's mean squared column)."""
    if ridge <= 0:
        return np.linalg.lstsq(phi, y, rcond=None)[0]
    g = phi.T @ phi
    lam = ridge * np.trace(g) / g.shape[0]
    return np.linalg.solve(g + lam * np.eye(g.shape[0]), phi.T @ y)


def _standardize_stats(a: NPArray) -> tuple[NPArray, NPArray]:
    mu = a.mean(axis=0)
    sd = a.std(axis=0)
    return mu, np.where(sd > 1e-8, sd, 1.0)


# ---------------------------------------------------------------------------- dictionaries


def monomial_index(n: int, degree: int) -> NPArray:
    """Index table of all monomials of degree <= `degree` in n variables.

    Returns:
      [F, degree] int: each row picks `degree` entries of [1, z_1..z_n] (index 0 is the constant)
      with non-decreasing indices; their product is one monomial. Row 0 is the constant, rows
      1..n the linear terms, in that order.
    """
    rows = list(itertools.combinations_with_replacement(range(n + 1), degree))
    return np.asarray(rows, dtype=np.int32).reshape(len(rows), degree)


def poly_features(z: Any, index: NPArray, xp: Any = jnp) -> Any:
    """Monomials of z, [..., n] -> [..., F], with `index` from `monomial_index` (numpy or jnp)."""
    one = xp.ones(z.shape[:-1] + (1,), dtype=z.dtype)
    z1 = xp.concatenate([one, z], axis=-1)
    return xp.prod(z1[..., index], axis=-1)


def _edmd_lift(xs: Any, params: dict, dictionary: str, degree: int, rbf_width: float,
               xp: Any = jnp) -> Any:
    """psi(x) = [standardised x, 1, nonlinear terms], [..., D] -> [..., L]."""
    d = xs.shape[-1]
    if dictionary == "poly":
        index = monomial_index(d, degree)
        # rows 1..d are the linear terms (already first), row 0 the constant
        poly = poly_features(xs, index, xp)
        return xp.concatenate([poly[..., 1:d + 1], poly[..., :1], poly[..., d + 1:]], axis=-1)
    c = params["centers"]
    sq = xp.sum(xp.square(xs[..., None, :] - c), axis=-1)
    rbf = xp.exp(-0.5 * sq / rbf_width**2)
    one = xp.ones(xs.shape[:-1] + (1,), dtype=xs.dtype)
    return xp.concatenate([xs, one, rbf], axis=-1)


def _kmeans(points: NPArray, k: int, seed: int, iters: int = 20) -> NPArray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) and Lloyd iterations, for RBF centres."""
    rng = np.random.default_rng(seed)
    n = points.shape[0]
    centers = [points[rng.integers(n)]]
    d2 = np.sum((points - centers[0]) ** 2, axis=1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else None
        centers.append(points[rng.choice(n, p=p)])
        d2 = np.minimum(d2, np.sum((points - centers[-1]) ** 2, axis=1))
    c = np.stack(centers)
    for _ in range(iters):
        lab = np.argmin(((points[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
        for j in range(k):
            sel = points[lab == j]
            if len(sel):
                c[j] = sel.mean(axis=0)
    return c


# ---------------------------------------------------------------------------- fitting


def fit_dmdc(x: Any, u: Any, *, stride: int = 1, dt: float = 1.0, rank: int | None = None,
             ridge: float = 0.0, affine: bool = True) -> LatentBaseline:
    """Fits DMDc, x_{k+1} = A x_k + B u_k + b, to latent trajectories.

    Args:
      x: [N, H+1, D] latent trajectories at the window times.
      u: [N, H*S, m] controls held on each frame interval.
      stride: S, frames per window interval. dt: seconds per frame (kept for reference).
      rank: truncate the SVD of the stacked snapshots [X; U; 1] to this rank (Proctor et al.'s
        truncated pseudo-inverse); None keeps all.
      ridge: relative Tikhonov regularisation (0: plain least squares).
      affine: fit the offset b (the latents are not centred).

    Returns:
      LatentBaseline(kind="dmdc").

    Raises:
      ValueError: on shapes that do not match, non-finite data, or rank < 1.
    """
    x, u = _check_traj(x, u, stride)
    n, h1, d = x.shape
    ub = control_blocks(u, stride)
    m = ub.shape[-1]
    xk = x[:, :-1].reshape(-1, d)
    y = x[:, 1:].reshape(-1, d)
    cols = [xk, ub.reshape(-1, m)] + ([np.ones((xk.shape[0], 1))] if affine else [])
    omega = np.concatenate(cols, axis=1)
    if rank is not None:
        if not (isinstance(rank, int) and 1 <= rank):
            raise ValueError(f"rank: expected a positive int or None, got {rank!r}")
        uu, s, vt = np.linalg.svd(omega, full_matrices=False)
        r = min(rank, int(np.sum(s > s[0] * 1e-12)))
        g = vt[:r].T @ ((uu[:, :r].T @ y) / s[:r, None])
    else:
        g = _ridge_lstsq(omega, y, ridge)
    a, b = g[:d].T, g[d:d + m].T
    off = g[d + m].T if affine else np.zeros(d)
    params = {"A": a, "B": b, "b": off}
    return LatentBaseline(params=_f32(params), kind="dmdc", dim=d, stride=stride, dt=float(dt))


@dataclass(frozen=True)
class EdmdcOptions:
    """eDMDc's settings (`fit_edmdc`).

    Fields:
      dictionary: "poly" (monomials of the standardised state up to `degree`, 2 to 4) or "rbf"
        (`n_centers` Gaussians at k-means centres of the standardised training latents, width
        `rbf_width`, default the median distance between centres).
      ridge: relative Tikhonov regularisation of the lifted regression.
      max_samples: snapshot pairs used at most (a deterministic subsample, `seed`).

    Raises:
      ValueError: an unknown dictionary, degree outside [2, 4] (poly) or n_centers < 1 (rbf).
    """

    dictionary: str = "poly"
    degree: int = 2
    n_centers: int = 64
    rbf_width: float | None = None
    ridge: float = 1e-6
    max_samples: int = 20000
    seed: int = 0

    def __post_init__(self):
        if self.dictionary not in ("poly", "rbf"):
            raise ValueError(f"dictionary: expected 'poly' or 'rbf', got {self.dictionary!r}")
        if self.dictionary == "poly" and not (isinstance(self.degree, int)
                                              and 2 <= self.degree <= 4):
            raise ValueError(f"degree: expected an int in [2, 4], got {self.degree!r}")
        if self.dictionary == "rbf" and not (isinstance(self.n_centers, int)
                                             and self.n_centers >= 1):
            raise ValueError(f"n_centers: expected a positive int, got {self.n_centers!r}")


def fit_edmdc(x: Any, u: Any, *, stride: int = 1, dt: float = 1.0,
              options: EdmdcOptions = EdmdcOptions()) -> LatentBaseline:
    """Fits eDMDc, the linear predictor psi(x_{k+1}) = A psi(x_k) + B u_k (Korda & Mezic 2018).

    Args:
      x, u, stride, dt: as in `fit_dmdc`.
      options: the dictionary, the regression's ridge and the subsample (EdmdcOptions).

    Returns:
      LatentBaseline(kind="edmdc").

    Raises:
      ValueError: on bad shapes.
    """
    x, u = _check_traj(x, u, stride)
    o = options
    n, h1, d = x.shape
    ub = control_blocks(u, stride)
    m = ub.shape[-1]
    mu, sd = _standardize_stats(x.reshape(-1, d))
    xs = (x - mu) / sd
    xk, y = xs[:, :-1].reshape(-1, d), xs[:, 1:].reshape(-1, d)
    uk = ub.reshape(-1, m)
    rng = np.random.default_rng(o.seed)
    if xk.shape[0] > o.max_samples:
        sel = np.sort(rng.choice(xk.shape[0], o.max_samples, replace=False))
        xk, y, uk = xk[sel], y[sel], uk[sel]
    params: dict[str, Any] = {"mu_x": mu, "sd_x": sd}
    width = 1.0
    if o.dictionary == "rbf":
        params["centers"], width = _rbf_dictionary(xs.reshape(-1, d), o, rng)
    zk = _edmd_lift(xk, params, o.dictionary, o.degree, width, np)
    zk1 = _edmd_lift(y, params, o.dictionary, o.degree, width, np)
    g = _ridge_lstsq(np.concatenate([zk, uk], axis=1), zk1, o.ridge)
    lifted = zk.shape[1]
    params["A"], params["B"] = g[:lifted].T, g[lifted:].T
    return LatentBaseline(params=_f32(params), kind="edmdc", dim=d, stride=stride, dt=float(dt),
                          dictionary=o.dictionary, degree=o.degree, rbf_width=width)


def _rbf_dictionary(pts: NPArray, o: EdmdcOptions,
                    rng: np.random.Generator) -> tuple[NPArray, float]:
    """(centres [R, D], width) of the Gaussians, from at most 5000 of the standardised points."""
    pts = pts[rng.choice(pts.shape[0], min(pts.shape[0], 5000), replace=False)]
    centers = _kmeans(pts, min(o.n_centers, pts.shape[0]), o.seed)
    if o.rbf_width is not None:
        return centers, float(o.rbf_width)
    dist = np.sqrt(((centers[:, None] - centers[None]) ** 2).sum(-1))
    off = dist[~np.eye(len(centers), dtype=bool)]
    return centers, float(np.median(off)) if off.size else 1.0


def stlsq(theta: NPArray, dxdt: NPArray, threshold: float, ridge: float = 0.0,
          max_iter: int = 20) -> NPArray:
    """Sequentially thresholded least squares (Brunton, Proctor & Kutz 2016, Algorithm in SI).

    Args:
      theta: [N, F] library evaluated on the samples.
      dxdt: [N, D] targets.
      threshold: coefficients with |xi| < threshold are set to zero, then the rest are refitted,
        until the support stops changing.
      ridge: relative Tikhonov regularisation of each least-squares solve (0: plain least
        squares by `lstsq`; > 0: normal equations on the support's block of the Gram matrix,
        which is computed once, so that many outputs and iterations stay cheap).

    Returns:
      xi: [F, D] sparse coefficients, dxdt ~= theta @ xi.
    """
    if ridge > 0:
        g = theta.T @ theta
        rhs = theta.T @ dxdt
        lam = ridge * np.trace(g) / g.shape[0]

        def solve(keep, j):
            sub = g[np.ix_(keep, keep)]
            return np.linalg.solve(sub + lam * np.eye(sub.shape[0]), rhs[keep, j])

        xi = np.linalg.solve(g + lam * np.eye(g.shape[0]), rhs)
    else:
        def solve(keep, j):
            return np.linalg.lstsq(theta[:, keep], dxdt[:, j], rcond=None)[0]

        xi = np.linalg.lstsq(theta, dxdt, rcond=None)[0]
    for _ in range(max_iter):
        small = np.abs(xi) < threshold
        xi_new = np.zeros_like(xi)
        for j in range(dxdt.shape[1]):
            keep = np.flatnonzero(~small[:, j])
            if keep.size:
                xi_new[keep, j] = solve(keep, j)
        if np.array_equal(np.abs(xi_new) > 0, np.abs(xi) > 0) and np.allclose(xi_new, xi):
            return xi_new
        xi = xi_new
    return xi


def fit_sindyc_from_derivatives(x: Any, u: Any, dxdt: Any, *, degree: int = 2,
                                threshold: float = 0.05, ridge: float = 1e-8,
                                standardize: bool = True) -> dict[str, NPArray]:
    """SINDYc regression on given samples: dx/dt ~= Theta(x, u) Xi, STLSQ-sparse.

    Args:
      x: [N, D] states. u: [N, m] controls. dxdt: [N, D] derivatives (or, for a discrete-time
        fit, the increments x_{k+1} - x_k).
      degree: polynomial degree of the library in (x, u).
      threshold: STLSQ threshold on the coefficients, in the units of dxdt per library unit.
      standardize: build the library on (x, u) standardised by their mean and std (better
        conditioned; then xi is in standardised units and `threshold` applies to those).

    Returns:
      {"xi": [F, D], "mu": [D+m], "sd": [D+m]} (mu = 0, sd = 1 when not standardised).
    """
    x = np.asarray(x, np.float64)
    u = np.asarray(u, np.float64)
    dxdt = np.asarray(dxdt, np.float64)
    if not (x.ndim == 2 and u.ndim == 2 and dxdt.shape == x.shape and u.shape[0] == x.shape[0]):
        raise ValueError(f"x, u, dxdt: expected [N, D], [N, m], [N, D]; got {x.shape}, "
                         f"{u.shape}, {dxdt.shape}")
    if not (isinstance(degree, int) and 1 <= degree <= 4):
        raise ValueError(f"degree: expected an int in [1, 4], got {degree!r}")
    if not threshold >= 0:
        raise ValueError(f"threshold: expected >= 0, got {threshold}")
    xu = np.concatenate([x, u], axis=1)
    if standardize:
        mu, sd = _standardize_stats(xu)
    else:
        mu, sd = np.zeros(xu.shape[1]), np.ones(xu.shape[1])
    theta = poly_features((xu - mu) / sd, monomial_index(xu.shape[1], degree), np)
    xi = stlsq(theta, dxdt, threshold, ridge)
    return {"xi": xi, "mu": mu, "sd": sd}


@dataclass(frozen=True)
class SindycOptions:
    """SINDYc's settings (`fit_sindyc`).

    Fields:
      degree, threshold, ridge: the library degree and STLSQ settings; the threshold applies to
        coefficients of the standardised library fitted to targets divided by their std.
      time: "continuous" or "discrete". substeps: RK4 steps per frame interval in the rollout.
      max_samples, seed: a deterministic subsample of the samples.

    Raises:
      ValueError: an unknown `time` or substeps < 1.
    """

    degree: int = 2
    threshold: float = 0.05
    ridge: float = 1e-6
    time: str = "continuous"
    substeps: int = 2
    max_samples: int = 20000
    seed: int = 0

    def __post_init__(self):
        if self.time not in ("continuous", "discrete"):
            raise ValueError(f"time: expected 'continuous' or 'discrete', got {self.time!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps: expected a positive int, got {self.substeps!r}")


def fit_sindyc(x: Any, u: Any, *, stride: int = 1, dt: float = 1.0,
               options: SindycOptions = SindycOptions()) -> LatentBaseline:
    """Fits SINDYc to latent trajectories at the window times.

    Continuous time: targets are the midpoint finite differences (x_{k+1} - x_k) / (S dt), paired
    with the midpoint state and the interval's (mean) control; the rollout integrates with RK4.
    Discrete time: targets are x_{k+1} - x_k paired with the control block of that interval.

    Args:
      x, u, stride, dt: as in `fit_dmdc`.
      options: the library, STLSQ, time and subsample settings (SindycOptions).

    Returns:
      LatentBaseline(kind="sindyc").

    Raises:
      ValueError: on bad shapes.
    """
    x, u = _check_traj(x, u, stride)
    o = options
    d = x.shape[-1]
    xs, us, ys = _sindy_samples(x, u, stride, dt, o.time)
    if xs.shape[0] > o.max_samples:
        sel = np.sort(np.random.default_rng(o.seed).choice(xs.shape[0], o.max_samples,
                                                           replace=False))
        xs, us, ys = xs[sel], us[sel], ys[sel]
    # targets per dimension in units of their standard deviation, so that `threshold` means the
    # same for every latent dimension and every encoder scale
    sd_y = np.where(ys.std(axis=0) > 1e-12, ys.std(axis=0), 1.0)
    params = fit_sindyc_from_derivatives(xs, us, ys / sd_y, degree=o.degree,
                                         threshold=o.threshold, ridge=o.ridge)
    params["xi"] = params["xi"] * sd_y
    return LatentBaseline(params=_f32(params), kind="sindyc", dim=d, stride=stride, dt=float(dt),
                          degree=o.degree, time=o.time, substeps=o.substeps)


def _sindy_samples(x: NPArray, u: NPArray, stride: int, dt: float,
                   time: str) -> tuple[NPArray, NPArray, NPArray]:
    """(states, controls, targets) of SINDYc's regression, one row per window interval."""
    n, h1, d = x.shape
    ub = control_blocks(u, stride)
    m = u.shape[-1]
    if time == "continuous":
        # midpoint rule: (x_{k+1} - x_k) / (S dt) = dx/dt at the interval's midpoint + O(h^2),
        # paired with the midpoint state and the control held on that interval (its mean over the
        # S frames when S > 1). Central differences at t_k would mix the controls of two
        # intervals, which biases the control coefficients when the control jumps every frame.
        xs = (0.5 * (x[:, 1:] + x[:, :-1])).reshape(-1, d)
        ys = ((x[:, 1:] - x[:, :-1]) / (stride * dt)).reshape(-1, d)
        us = ub.reshape(n, h1 - 1, stride, m).mean(axis=2).reshape(-1, m)
    else:
        xs, us = x[:, :-1].reshape(-1, d), ub.reshape(-1, ub.shape[-1])
        ys = (x[:, 1:] - x[:, :-1]).reshape(-1, d)
    return xs, us, ys


SINDY_THRESHOLDS = (0.02, 0.05, 0.1, 0.2, 0.5)


def select_sindyc(x: Any, u: Any, *, stride: int = 1, dt: float = 1.0,
                  degrees: tuple[int, ...] = (2, 1),
                  thresholds: tuple[float, ...] = SINDY_THRESHOLDS, val_fraction: float = 0.2,
                  seed: int = 0, options: SindycOptions = SindycOptions()
                  ) -> tuple[LatentBaseline, dict[str, Any]]:
    """SINDYc with its library degree and STLSQ threshold picked by held-out rollouts.

    In a learned latent space of tens of dimensions a degree-2 library has hundreds of terms,
    and a fit that matches the finite-difference derivatives well can still blow up when it is
    integrated (measured: every 2 s rollout of a 32-d latent diverged with the default threshold).
    So every (degree, threshold) is fitted on a random (1 - val_fraction) of the windows and
    rolled out from x(t_0) over the other windows' full length; the setting with the lowest mean
    squared rollout error wins, a setting with any non-finite rollout is never picked unless all
    have one (then the one with the most finite windows), and the winner is refitted on all
    windows.

    Args:
      x, u, stride, dt: as in `fit_sindyc` ([N, H+1, D] latents, [N, H*S, m] controls).
      degrees, thresholds: the settings tried. val_fraction: share of windows held out
        (at least one). seed: the split. options: `fit_sindyc`'s other settings (its degree
        and threshold are the grid's).

    Returns:
      (model, info): info = {"degree", "threshold", "val_error" (None if not finite),
      "finite_fraction", "tried": [(degree, threshold, val_error or None, finite_fraction)]}.

    Raises:
      ValueError: fewer than 2 windows, an empty grid, or val_fraction outside (0, 1).
    """
    x, u = _check_traj(x, u, stride)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"x: select_sindyc needs >= 2 windows (one to validate on), got {n}")
    if not degrees or not thresholds:
        raise ValueError(f"degrees, thresholds: expected non-empty, got {degrees}, {thresholds}")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction: expected in (0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = min(max(1, int(round(val_fraction * n))), n - 1)
    val, fit = perm[:n_val], perm[n_val:]
    x0 = jnp.asarray(x[val, 0], jnp.float32)
    uv = jnp.asarray(u[val], jnp.float32)
    tried = []
    for deg in degrees:
        for thr in thresholds:
            mdl = fit_sindyc(x[fit], u[fit], stride=stride, dt=dt,
                             options=dataclasses.replace(options, degree=deg, threshold=thr))
            xh = np.asarray(jit_rollout_baseline(mdl, x0, uv), np.float64)
            ok = np.all(np.isfinite(xh), axis=(1, 2))
            err = float(np.mean(np.sum((xh - x[val]) ** 2, axis=-1))) if ok.all() else None
            tried.append((deg, thr, err, float(ok.mean())))
    finite = [t for t in tried if t[2] is not None]
    best = (min(finite, key=lambda t: t[2]) if finite
            else max(tried, key=lambda t: t[3]))  # first of the ties: grid order
    model = fit_sindyc(x, u, stride=stride, dt=dt,
                       options=dataclasses.replace(options, degree=best[0], threshold=best[1]))
    info = {"degree": best[0], "threshold": best[1], "val_error": best[2],
            "finite_fraction": best[3], "tried": tried}
    return model, info


def fit_hold(x: Any, u: Any, *, stride: int = 1, dt: float = 1.0) -> LatentBaseline:
    """The persistence model x(t) = x(t_0); x, u are checked like the fitted models' data."""
    xs, _ = _check_traj(x, u, stride)
    return LatentBaseline(params={}, kind="hold", dim=xs.shape[-1], stride=stride, dt=dt)


def fit_baseline(kind: str, x: Any, u: Any, *, stride: int, dt: float,
                 **options: Any) -> LatentBaseline:
    """Fits the baseline named `kind` (one of KINDS); options go to its fitter (eDMDc and
    SINDYc take `options=EdmdcOptions(...)` / `SindycOptions(...)`)."""
    fitters = {"hold": fit_hold, "dmdc": fit_dmdc, "edmdc": fit_edmdc, "sindyc": fit_sindyc}
    if kind not in fitters:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    return fitters[kind](x, u, stride=stride, dt=dt, **options)


def _f32(params: dict[str, Any]) -> dict[str, Array]:
    return {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}


# ---------------------------------------------------------------------------- rollout


def sindy_rhs(model: LatentBaseline, x: Array, u: Array) -> Array:
    """The fitted SINDYc vector field Theta(x, u) Xi, [..., D], [..., m] -> [..., D]."""
    p = model.params
    xu = (jnp.concatenate([x, u], axis=-1) - p["mu"]) / p["sd"]
    theta = poly_features(xu, monomial_index(xu.shape[-1], model.degree))
    return theta @ p["xi"]


def rollout_baseline(model: LatentBaseline, x0: Array, u: Array) -> Array:
    """Rolls a fitted baseline out from x(t_0) under recorded controls.

    Args:
      model: a LatentBaseline (a pytree: jit with it as an ordinary argument).
      x0: [B, D] latents at t_0.
      u: [B, H*S, m] controls held on each frame interval.

    Returns:
      x_hat: [B, H+1, D] at the window times t_0..t_H (x_hat[:, 0] = x0). A diverging model gives
      non-finite values, which the metrics keep (they are the baseline's honest result).
    """
    s = model.stride
    h = u.shape[1] // s
    if model.kind == "hold":
        xs = jnp.broadcast_to(x0, (h,) + x0.shape)
    elif model.kind == "dmdc":
        xs = _dmdc_states(model, x0, control_blocks(u, s))
    elif model.kind == "edmdc":
        xs = _edmdc_states(model, x0, control_blocks(u, s))
    elif model.kind == "sindyc" and model.time == "discrete":
        xs = _sindyc_discrete_states(model, x0, control_blocks(u, s))
    elif model.kind == "sindyc":
        xs = _sindyc_rk4_states(model, x0, u)[s - 1::s]
    else:
        raise ValueError(f"model.kind: expected one of {KINDS}, got {model.kind!r}")
    return jnp.concatenate([x0[:, None], jnp.swapaxes(xs, 0, 1)[:, :h]], axis=1)


def _dmdc_states(model: LatentBaseline, x0: Array, ub: Array) -> Array:
    """[H, B, D] states at t_1..t_H under the control blocks ub [B, H, S*m]."""
    p = model.params

    def step(xk, uk):
        xn = xk @ p["A"].T + uk @ p["B"].T + p["b"]
        return xn, xn

    return jax.lax.scan(step, x0, jnp.swapaxes(ub, 0, 1))[1]


def _edmdc_states(model: LatentBaseline, x0: Array, ub: Array) -> Array:
    """[H, B, D] states at t_1..t_H: the lifted state stepped, read out by its first D."""
    p = model.params
    z0 = _edmd_lift((x0 - p["mu_x"]) / p["sd_x"], p, model.dictionary, model.degree,
                    model.rbf_width)

    def step(z, uk):
        zn = z @ p["A"].T + uk @ p["B"].T
        return zn, zn[:, :model.dim] * p["sd_x"] + p["mu_x"]

    return jax.lax.scan(step, z0, jnp.swapaxes(ub, 0, 1))[1]


def _sindyc_discrete_states(model: LatentBaseline, x0: Array, ub: Array) -> Array:
    """[H, B, D] states at t_1..t_H of x_{k+1} = x_k + Theta(x_k, u_k) Xi."""

    def step(xk, uk):
        xn = xk + sindy_rhs(model, xk, uk)
        return xn, xn

    return jax.lax.scan(step, x0, jnp.swapaxes(ub, 0, 1))[1]


def _sindyc_rk4_states(model: LatentBaseline, x0: Array, u: Array) -> Array:
    """[H*S, B, D] states at every frame: `substeps` RK4 steps per frame, its control held."""
    hstep = model.dt / model.substeps

    def frame(xk, uj):
        def rk4(y, _):
            k1 = sindy_rhs(model, y, uj)
            k2 = sindy_rhs(model, y + 0.5 * hstep * k1, uj)
            k3 = sindy_rhs(model, y + 0.5 * hstep * k2, uj)
            k4 = sindy_rhs(model, y + hstep * k3, uj)
            return y + hstep / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), None

        y, _ = jax.lax.scan(rk4, xk, None, length=model.substeps)
        return y, y

    return jax.lax.scan(frame, x0, jnp.swapaxes(u, 0, 1))[1]


# one jitted wrapper (one compile cache) for the evaluation and `select_sindyc`
jit_rollout_baseline = jax.jit(rollout_baseline)

__all__ = [
    "KINDS", "EdmdcOptions", "LatentBaseline", "SINDY_THRESHOLDS", "SindycOptions",
    "control_blocks", "fit_baseline",
    "fit_dmdc", "fit_edmdc", "fit_hold", "fit_sindyc", "fit_sindyc_from_derivatives",
    "jit_rollout_baseline", "monomial_index",
    "poly_features", "rollout_baseline", "select_sindyc", "sindy_rhs", "stlsq",
]
