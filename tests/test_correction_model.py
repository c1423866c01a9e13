"""Reference model training/saving and the correction core (calibration.reference_model,
processing.correction), on synthetic data with a known answer."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from calibration.model import CalibrationError
from calibration.reference_model import (
    ReferenceDataset,
    load_reference_model,
    split_indices,
    train_reference_model,
)
from processing.cloud import SpectralCloud
from processing.correction import (
    FLAG_ABOVE_BOUND,
    FLAG_EDGE,
    FLAG_NEAR_ZERO,
    FLAG_NEGATIVE,
    FLAG_NO_REFERENCE,
    FLAG_SATURATED,
    AnnReference,
    CorrectionBounds,
    SearchReference,
    correct_cloud,
    reflectance_from_rates,
)
from processing.lightfield import feature_names

WL = np.array([650.0, 750.0, 850.0])


def lambert_rate(f):
    """A reference whose signal follows cos(theta_p) / d_p^2, per band gain."""
    d, th = f[:, 0], np.radians(f[:, 2])
    return np.clip(np.cos(th), 0, None)[:, None] * (1e6 / d**2)[:, None] * np.array([1.0, 2.0, 1.5])


def synthetic_dataset(n_groups=12, per=300, seed=0):
    rng = np.random.default_rng(seed)
    n = n_groups * per
    f = np.column_stack(
        [
            rng.uniform(600, 900, n),
            rng.uniform(700, 1000, n),
            rng.uniform(0, 85, n),
            rng.uniform(0, 85, n),
            rng.uniform(0, 180, n),
            rng.uniform(-200, 200, (n, 3)),
        ]
    )
    rate = lambert_rate(f) + rng.normal(0, 0.01, (n, 3))
    groups = np.repeat(np.arange(n_groups), per)
    return ReferenceDataset(
        f,
        feature_names(1),
        rate,
        WL,
        groups,
        dark_dn=np.full(3, 16.0),
        reference_reflectance=np.full(3, 0.97),
    )


@pytest.fixture(scope="module")
def model():
    return train_reference_model(
        synthetic_dataset(),
        station_id="s1",
        max_epochs=150,
        lr=1e-2,
        batch_size=256,
        patience=25,
        seed=1,
    )


def test_split_by_position_is_disjoint():
    g = np.repeat(np.arange(20), 5)
    tr, va, te = split_indices(len(g), g, seed=3)
    assert (
        set(g[tr]).isdisjoint(g[te])
        and set(g[va]).isdisjoint(g[te])
        and set(g[tr]).isdisjoint(g[va])
    )
    assert len(set(g[te])) == 3 and len(set(g[va])) == 3
    with pytest.raises(ValueError, match="sum to 1"):
        split_indices(10, None, (0.5, 0.2, 0.2))


def test_training_fits_and_reports_held_out_metrics(model):
    t = model.metrics["test"]
    assert model.metrics["split"] == "rig position"
    assert len(t["r2_per_band"]) == 3 and len(t["rmse_per_band"]) == 3
    assert t["r2_mean"] > 0.97
    # the signal depends on d_p and theta_p only: their permutation importance dominates
    imp = model.metrics["permutation_importance"]
    assert min(imp["d_p"], imp["theta_p"]) > 5 * max(imp["x"], imp["theta"], imp["d_v"])
    assert model.feature_weights.max() == pytest.approx(1.0)


def test_training_is_deterministic():
    ds = synthetic_dataset(n_groups=6, per=100)
    a = train_reference_model(ds, max_epochs=5, seed=4, batch_size=128)
    b = train_reference_model(ds, max_epochs=5, seed=4, batch_size=128)
    for k in a.state:
        assert np.array_equal(a.state[k].numpy(), b.state[k].numpy())


def test_save_load_roundtrip_and_refusals(model, tmp_path):
    path = model.save(tmp_path / "s1.reference.json")
    meta = json.loads(path.read_text())
    assert (
        meta["station_id"] == "s1"
        and meta["normalisation"]["x_min"]
        and meta["metrics"]["test"]["r2_per_band"]
    )
    back = load_reference_model(path, "s1")
    f = synthetic_dataset(2, 50, seed=9).features
    assert np.allclose(back.predict(f), model.predict(f), atol=1e-5)
    assert back.database_features.shape[1] == 8
    with pytest.raises(CalibrationError, match="not 'other'"):
        load_reference_model(path, "other")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="line 1"):
        load_reference_model(bad)
    meta["normalisation"]["x_min"] = [0.0]
    (tmp_path / "short.json").write_text(json.dumps(meta))
    with pytest.raises(CalibrationError, match="x_min"):
        load_reference_model(tmp_path / "short.json")


def test_too_few_samples_refused():
    ds = synthetic_dataset(3, 10)
    with pytest.raises(CalibrationError, match="only 30"):
        train_reference_model(ds)


def test_reflectance_flags():
    pr = np.array([[-1.0, 0.001, 5.0, 2.0, 1.0]])
    rr = np.array([[10.0, 10.0, 4.0, 0.0, 10.0]])
    refl, flags = reflectance_from_rates(
        pr,
        rr,
        np.ones(5),
        CorrectionBounds(near_zero=0.005, upper=1.0),
        saturated=np.array([[0, 0, 0, 0, 1]], bool),
    )
    assert flags[0, 0] == FLAG_NEGATIVE and refl[0, 0] == pytest.approx(-0.1)
    assert flags[0, 1] == FLAG_NEAR_ZERO
    assert flags[0, 2] == FLAG_ABOVE_BOUND and refl[0, 2] == pytest.approx(1.25)
    assert flags[0, 3] == FLAG_NO_REFERENCE and np.isnan(refl[0, 3])
    assert flags[0, 4] == FLAG_SATURATED and refl[0, 4] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="differ in shape"):
        reflectance_from_rates(pr, rr[:, :3], np.ones(5))


def test_search_uses_kdtree_and_matches_brute_force(model):
    s = SearchReference(model)
    rng = np.random.default_rng(2)
    q = synthetic_dataset(1, 200, seed=5).features
    got = s.predict(q)
    # brute-force weighted Euclidean nearest neighbour over the whole database
    qn = model.normalise(q) * s.scale
    db = model.database_features * s.scale
    d2 = ((qn[:, None, :] - db[None, :, :]) ** 2).sum(-1)
    want = model.database_rate[np.argmin(d2, 1)]
    assert np.allclose(got, want)
    assert isinstance(s.tree, cKDTree)
    with pytest.raises(ValueError, match="non-negative"):
        SearchReference(model, weights=np.zeros(8))
    del rng


def plane_cloud(rho=0.4, n=24):
    """A flat organised patch at z=0 seen from above, lit from above: the DN a Lambertian
    surface of reflectance rho gives under lambert_rate (reference reflectance 0.97)."""
    r, c = np.mgrid[0:n, 0:n]
    pts = np.column_stack([c.ravel() * 2.0 - n, r.ravel() * 2.0 - n, np.zeros(n * n)])
    view = np.array([0.0, -300.0, 700.0])
    lamp = np.array([[100.0, 0.0, 700.0]])
    from processing.lightfield import light_field_features

    lf = light_field_features(pts, np.tile([0, 0, 1.0], (len(pts), 1)), view, lamp)
    rate = lambert_rate(lf.features) * rho / 0.97
    dn = rate * 10.0 + 16.0
    cloud = SpectralCloud(
        pts,
        dn.astype(np.float32),
        WL,
        grid_index=np.column_stack([r.ravel(), c.ravel()]),
        grid_shape=(n, n),
        view_origin_mm=view,
    )
    return cloud, lamp


def test_correct_cloud_recovers_reflectance(model):
    cloud, lamp = plane_cloud()
    for pred in (AnnReference(model), SearchReference(model)):
        out, info = correct_cloud(cloud, pred, lamp, 10.0, np.full(3, 16.0), np.full(3, 0.97))
        assert out.quantity == "reflectance"
        # the patch border reads as the patch (one surface, one reflectance): corrected, not
        # flagged; flagging the whole outer ring (edge_mixed_tolerance=None) marks it
        assert not np.any(info["flags"] & FLAG_EDGE)
        _, ring = correct_cloud(
            cloud,
            pred,
            lamp,
            10.0,
            np.full(3, 16.0),
            np.full(3, 0.97),
            edge_mixed_tolerance=None,
        )
        interior = ~np.any(ring["flags"] & FLAG_EDGE, 1)
        assert interior.sum() > 200 and not interior.all()
        err = np.abs(out.spectra[interior] - 0.4)
        assert np.median(err) < (0.02 if pred.method == "ann" else 0.06), pred.method
        assert out.reflectance_flags.shape == out.spectra.shape


def test_correct_cloud_refuses_bad_input(model):
    cloud, lamp = plane_cloud()
    with pytest.raises(ValueError, match="lamp count"):
        correct_cloud(
            cloud, AnnReference(model), np.vstack([lamp, lamp]), 10.0, np.full(3, 16.0), np.ones(3)
        )
    with pytest.raises(ValueError, match="integration_ms"):
        correct_cloud(cloud, AnnReference(model), lamp, 0.0, np.full(3, 16.0), np.ones(3))
    cloud.view_origin_mm = None
    with pytest.raises(ValueError, match="view_origin_mm"):
        correct_cloud(cloud, AnnReference(model), lamp, 10.0, np.full(3, 16.0), np.ones(3))
