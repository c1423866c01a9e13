"""ReferenceModel.predict with the scalings folded into the layers gives what the net gives on
the min-max normalised features, NaN for rows with a NaN or infinite feature."""

from __future__ import annotations

import numpy as np
import torch

from calibration.reference_model import ReferenceModel, _MLP


def _model(rng: np.random.Generator, n_in: int = 8, n_out: int = 25) -> ReferenceModel:
    torch.manual_seed(1)
    net = _MLP(n_in, 20, n_out)
    x_min = rng.uniform(-50, 500, n_in)
    x_max = x_min + rng.uniform(1, 300, n_in)
    x_max[3] = x_min[3]  # a constant feature: span 1, as at training
    return ReferenceModel(
        "s",
        [f"f{k}" for k in range(n_in)],
        np.linspace(650, 950, n_out),
        x_min,
        x_max,
        rng.uniform(0, 5, n_out),
        rng.uniform(20, 60, n_out),
        20,
        net.state_dict(),
    )


def test_folded_predict_matches_the_net_on_normalised_features():
    rng = np.random.default_rng(0)
    m = _model(rng)
    f = m.x_min + rng.uniform(-0.2, 1.2, (5000, 8)) * np.where(
        m.x_max > m.x_min, m.x_max - m.x_min, 1.0
    )
    f[17, 2] = np.nan
    f[40, 5] = np.inf
    f[41, 0] = -np.inf
    with torch.inference_mode():
        xn = np.nan_to_num(m.normalise(f), nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        want = m.net(torch.from_numpy(xn)).numpy() * (m.y_max - m.y_min) + m.y_min
    got = m.predict(f, chunk=777)
    assert got.dtype == np.float32 and got.shape == (5000, 25)
    bad = np.zeros(5000, bool)
    bad[[17, 40, 41]] = True
    assert np.isnan(got[bad]).all() and np.isfinite(got[~bad]).all()
    np.testing.assert_allclose(got[~bad], want[~bad], rtol=2e-5, atol=2e-5 * float(np.max(m.y_max)))
    np.testing.assert_allclose(m.predict(f, threads=2)[~bad], got[~bad], rtol=1e-6)
    assert torch.get_num_threads() >= 1


def test_predict_restores_torch_threads_and_names_bad_shapes():
    rng = np.random.default_rng(1)
    m = _model(rng)
    before = torch.get_num_threads()
    m.predict(np.zeros((10, 8)), threads=1)
    assert torch.get_num_threads() == before
    import pytest

    with pytest.raises(ValueError, match=r"features must be \(N, 8\)"):
        m.predict(np.zeros((10, 7)))
