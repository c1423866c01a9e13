"""The separable reference rate (processing.reference_shape; issue 23 item 9): the geometry from
the model, the spectral shape from the reference samples, so band ratios carry no per-band model
error."""

from __future__ import annotations

import numpy as np
import pytest

from processing.reference_shape import SeparableReference, reference_shape, separability

SHAPE = np.linspace(0.6, 1.4, 12)


class _Noisy:
    """A reference model whose per-band rates carry independent 3 % errors around g(x) SHAPE."""

    names = ["d_p", "theta_p"]
    method = "test"

    def predict(self, features):
        g = 100.0 / (1.0 + features[:, 0])
        err = 1 + 0.03 * np.random.default_rng(int(features[0, 1])).normal(size=(len(g), 12))
        return (g[:, None] * SHAPE[None, :] * err).astype(np.float32)


def test_the_shape_of_separable_samples_and_their_residual():
    rng = np.random.default_rng(0)
    g = rng.uniform(5, 50, 500)
    db = g[:, None] * SHAPE * (1 + 0.01 * rng.normal(size=(500, 12)))
    s = reference_shape(db)
    assert np.allclose(s / s.mean(), SHAPE / SHAPE.mean(), rtol=0.003)
    assert separability(db) < 0.01  # ~ the 1 % sample noise
    # a shape that changes with the geometry is not separable
    tilt = db * np.linspace(-1, 1, 12)[None, :] * (g[:, None] - 25) / 100 + db
    assert separability(tilt) > 2 * separability(db)
    with pytest.raises(ValueError, match="usable samples"):
        reference_shape(-db[:20])
    with pytest.raises(ValueError, match="samples, bands"):
        reference_shape(db[0])


def test_separable_rates_keep_the_band_ratio_and_the_size():
    feats = np.column_stack([np.linspace(0, 3, 400), np.full(400, 7.0)])
    inner = _Noisy()
    sep = SeparableReference(inner, SHAPE * 2.0)  # the scale of the shape does not matter
    r_in = inner.predict(feats)
    r = sep.predict(feats)
    ratio_in = r_in[:, -1] / r_in[:, 0]
    ratio = r[:, -1] / r[:, 0]
    assert np.std(ratio_in) > 0.03 and np.allclose(ratio, SHAPE[-1] / SHAPE[0], rtol=1e-5)
    # the size (band mean) stays the model's within its noise averaged over 12 bands
    assert np.allclose(r.mean(1), r_in.mean(1), rtol=0.03)
    out = np.empty_like(r)
    sep.predict_into(feats, out)
    np.testing.assert_allclose(out, r, rtol=1e-6)
    assert sep.names == inner.names and sep.method == "test"
    with pytest.raises(ValueError, match="positive"):
        SeparableReference(inner, -SHAPE)
    with pytest.raises(ValueError, match="bands"):
        SeparableReference(inner, SHAPE[:5]).predict(feats)


def test_the_stage_option_is_checked():
    from plantfuse_station.stages.contracts import StageOptions

    assert StageOptions().reference_shape == "model"
    with pytest.raises(ValueError, match="reference_shape"):
        StageOptions(reference_shape="flat")  # type: ignore[arg-type]
