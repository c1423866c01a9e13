"""calibration.fit.covariance_at with clusters: residuals that share errors (neighbouring gauge
corners) raise the parameters' variance to the cluster-robust one; independent ones leave it."""

from __future__ import annotations

import numpy as np

from calibration.fit import covariance_at


def _line_fit(shared_sd: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """y = a + b x over 40 clusters of 10 points; each cluster shares an offset of ``shared_sd``."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-1.0, 1.0, 400)
    cl = np.repeat(np.arange(40), 10)
    y = 1.0 + 2.0 * x + rng.normal(0, 0.1, 400) + rng.normal(0, shared_sd, 40)[cl]
    a = np.column_stack([np.ones_like(x), x])
    beta = np.linalg.lstsq(a, y, rcond=None)[0]
    return beta, cl, (lambda p: y - a @ p)  # type: ignore[return-value]


def test_shared_errors_raise_the_variance_to_the_true_spread():
    beta, cl, resid = _line_fit(0.1, 0)
    plain = covariance_at(resid, beta)
    robust = covariance_at(resid, beta, clusters=cl)
    assert np.all(np.diag(robust) >= np.diag(plain))
    # the intercept's spread over repeated draws is what the robust sigma should say
    spread = np.std([_line_fit(0.1, s)[0][0] for s in range(1, 200)])
    assert 0.6 < np.sqrt(robust[0, 0]) / spread < 1.6
    assert np.sqrt(plain[0, 0]) / spread < 0.5  # the independent-residual sigma is far too small


def test_independent_residuals_keep_the_least_squares_covariance():
    beta, cl, resid = _line_fit(0.0, 3)
    plain = covariance_at(resid, beta)
    robust = covariance_at(resid, beta, clusters=cl)
    assert np.allclose(np.sqrt(np.diag(robust)), np.sqrt(np.diag(plain)), rtol=0.5)
    assert np.all(np.diag(robust) >= np.diag(plain))
