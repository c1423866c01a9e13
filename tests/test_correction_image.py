"""processing.correction_image.correct_image (issue 27 item 4) gives what the three-step path
(light-field features -> the reference model's predict -> reflectance_from_rates) gives, to
float32 rounding: reflectance within 1e-5 relative (a few float32 ulps through the net's two
layers and the division), the same NaNs, the same flags."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.bench_correction_speed import synthetic_image
from processing.correction import (
    FLAG_SATURATED,
    AnnReference,
    CorrectionBounds,
    SearchReference,
    reflectance_from_rates,
)
from processing.correction_image import correct_image
from processing.lightfield import light_field_features

REL = 1e-5


def _three_step(im, predictor, max_dn=None):
    m = im["model"]
    lf = light_field_features(im["points"], im["normals"], im["view"], im["lamps"])
    cols = [lf.names.index(c) for c in predictor.names]
    r = predictor.predict(lf.features[:, cols])
    plant = (np.asarray(im["dn"], np.float32) - np.asarray(im["dark"], np.float32)) / np.float32(
        im["integration_ms"]
    )
    sat = None if max_dn is None else im["dn"] >= max_dn
    return reflectance_from_rates(
        plant, r, m.reference_reflectance, CorrectionBounds(), m.y_max, sat
    )


@pytest.fixture(scope="module")
def image():
    im = synthetic_image(6_000, seed=3)
    im["normals"][:40] = np.nan  # no normal: no features, no reference
    im["normals"][40:60] = 0.0
    return im


def _fast(im, predictor, **kw):
    m = im["model"]
    return correct_image(
        im["points"],
        im["normals"],
        im["view"],
        im["lamps"],
        predictor,
        im["dn"],
        im["dark"],
        im["integration_ms"],
        m.reference_reflectance,
        CorrectionBounds(),
        m.y_max,
        **kw,
    )


def _assert_same(a_refl, a_flags, b_refl, b_flags, min_finite=0.9):
    assert np.array_equal(np.isnan(a_refl), np.isnan(b_refl))
    ok = np.isfinite(a_refl)
    assert ok.mean() > min_finite
    rel = np.abs(a_refl[ok] - b_refl[ok]) / np.maximum(np.abs(b_refl[ok]), 1e-3)
    assert rel.max() <= REL, rel.max()
    assert np.array_equal(a_flags, b_flags)


@pytest.mark.parametrize("workers,chunk", [(1, 1000), (2, 512), (3, 1 << 13)])
def test_ann_one_pass_equals_three_steps(image, workers, chunk):
    ann = AnnReference(image["model"])
    ref, ref_flags = _three_step(image, ann, max_dn=3500)
    got = _fast(image, ann, workers=workers, chunk=chunk, max_dn=3500)
    _assert_same(got.reflectance, got.flags, ref, ref_flags)
    assert np.isnan(got.reflectance[:60]).all()
    assert ((got.flags & FLAG_SATURATED) != 0).any()
    flags = got.flags & ~np.uint8(FLAG_SATURATED)
    assert np.unique(flags).size >= 3  # several flag kinds met, not a trivial image


def test_search_predictor_without_block_form(image):
    search = SearchReference(image["model"], workers=1)
    ref, ref_flags = _three_step(image, search)
    got = _fast(image, search, workers=2, chunk=700)
    assert np.array_equal(got.reflectance, ref, equal_nan=True)
    assert np.array_equal(got.flags, ref_flags)


def test_bad_input_names_the_field(image):
    ann = AnnReference(image["model"])
    with pytest.raises(ValueError, match="dn must be"):
        im = dict(image, dn=image["dn"][:10])
        _fast(im, ann)
    with pytest.raises(ValueError, match="normals shape"):
        _fast(dict(image, normals=image["normals"][:10]), ann)
    with pytest.raises(ValueError, match="workers"):
        _fast(image, ann, workers=0)
    with pytest.raises(ValueError, match="lamp count differs"):
        _fast(dict(image, lamps=np.vstack([image["lamps"], image["lamps"]])), ann)


@pytest.mark.parametrize("lamps_n,per_point_view", [(1, False), (3, True)])
def test_features_block_equals_light_field_features(lamps_n, per_point_view):
    from processing.correction_image import features_block

    rng = np.random.default_rng(lamps_n)
    p = rng.uniform(-200, 200, (3000, 3))
    n = rng.normal(size=(3000, 3))
    n[:5] = np.nan
    n[5:8] = 0.0
    lamps = rng.uniform(-800, 800, (lamps_n, 3))
    vo = rng.uniform(-900, 900, (3000, 3)) if per_point_view else np.array([55.0, -750.0, 780.0])
    if per_point_view:  # one viewer along the point's normal: the degenerate azimuth
        vo[8] = p[8] + 100 * n[8] / np.linalg.norm(n[8])
    ref = light_field_features(p, n, vo, lamps).features
    got = np.empty_like(ref)
    features_block(p, n, vo, lamps, got)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    ok = np.isfinite(ref)
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-9, atol=1e-9)


@pytest.fixture(scope="module")
def lattice():
    from benchmarks.bench_correction_speed import lattice_image

    return lattice_image((60, 96), n_points=60 * 96 - 300, seed=4)


def test_correct_cloud_one_pass_equals_three_steps(lattice):
    """The station's correction stage path (processing.correction.correct_cloud) on the one-pass
    core gives today's three-step outputs: reflectance, every flag (edges, normal fit, cast
    shadows, saturation among them), the light-field features on the cloud and the
    intermediates."""
    from processing.correction import FLAG_EDGE, FLAG_SHADOW, INTERMEDIATES, correct_cloud

    cloud, kw = lattice
    cloud.spectra[:50, 3] = 4095.0  # saturated
    slow, si = correct_cloud(cloud, **kw, one_pass=False)
    fast, fi = correct_cloud(cloud, **kw)
    # the lattice's edges and discs put ~15 % of the points outside the reference's support
    _assert_same(fast.spectra, fi["flags"], slow.spectra, si["flags"], min_finite=0.7)
    assert np.array_equal(fast.reflectance_flags, slow.reflectance_flags)
    for bit in (FLAG_EDGE, FLAG_SHADOW, FLAG_SATURATED):
        assert np.any(fi["flags"] & bit), bit  # the lattice meets every geometric flag
    assert set(fi) == {"flags", *INTERMEDIATES}
    np.testing.assert_array_equal(fi["plant_rate"], si["plant_rate"])
    ok = np.isfinite(si["reference_rate"])
    assert np.array_equal(ok, np.isfinite(fi["reference_rate"]))
    np.testing.assert_allclose(fi["reference_rate"][ok], si["reference_rate"][ok], rtol=REL)
    assert fi["features"].dtype == np.float64
    np.testing.assert_allclose(fi["features"], si["features"], rtol=1e-9, atol=1e-9)
    assert fast.attributes["light_field"].dtype == np.float32
    np.testing.assert_allclose(
        fast.attributes["light_field"], slow.attributes["light_field"], rtol=1e-6
    )
    assert fast.meta["light_field_names"] == slow.meta["light_field_names"]
    np.testing.assert_array_equal(fast.normals, slow.normals)


def test_correct_cloud_keeps_only_what_is_asked(lattice):
    from processing.correction import correct_cloud

    cloud, kw = lattice
    full, fi = correct_cloud(cloud, **kw)
    part, pi = correct_cloud(cloud, **kw, keep=("plant_rate",))
    assert set(pi) == {"flags", "plant_rate"}
    assert np.array_equal(part.spectra, full.spectra, equal_nan=True)
    assert np.array_equal(pi["flags"], fi["flags"])
    np.testing.assert_allclose(
        part.attributes["light_field"], full.attributes["light_field"], rtol=1e-6
    )
    with pytest.raises(ValueError, match="keep names \\['rates'\\]"):
        correct_cloud(cloud, **kw, keep=("rates",))


def test_output_arrays_are_checked(image):
    ann = AnnReference(image["model"])
    n, n_b = image["dn"].shape
    with pytest.raises(ValueError, match="plant_rate_out must be a C-contiguous float32"):
        _fast(image, ann, plant_rate_out=np.empty((n, n_b)))
    with pytest.raises(ValueError, match="features_out"):
        _fast(image, ann, features_out=np.empty((n - 1, 8)))
    got = np.empty((n, n_b), np.float32)
    rates = _fast(image, ann, reference_rate_out=got, chunk=999)
    want = ann.predict(
        light_field_features(
            image["points"], image["normals"], image["view"], image["lamps"]
        ).features
    )
    ok = np.isfinite(want)
    assert np.array_equal(ok, np.isfinite(got)) and rates.reflectance.shape == got.shape
    np.testing.assert_allclose(got[ok], want[ok], rtol=REL)
