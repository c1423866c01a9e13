"""The paper's model comparison (001_..., "Model comparison", Table 2) on the simulated hemisphere
references: linear regression, decision tree, random forest, SVM, Gaussian process regression
and the ANN, each with the 3 (x, y, z), 5 (distances and angles) and 8 input features, R2 and RMSE
of the min-max normalised reference DN on held-out rig positions (the paper used 5-fold cross
validation over pixels; held-out positions are the stricter test of a reference model).

Uses the reference data set cached by ``python -m benchmarks correction`` (it captures one if
there is none). SVM and GPR scale badly with samples, so they are fitted on a random subsample
(``SMALL``); every model is scored on the same test positions. scikit-learn is used here only,
never on a product code path.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.common import Figure
from calibration.reference_model import r2_rmse, split_indices, train_reference_model
from processing.lightfield import feature_subset

SMALL = 3000


def _dataset(quick: bool, smoke: bool = False):
    from benchmarks import bench_correction as bc
    from plantfuse_station.config import load_station
    from plantfuse_station.geometry import geometry_path, load_geometry

    cfg = load_station(bc.CONFIG)
    geo = load_geometry(geometry_path(cfg), cfg.station_id)
    n = cfg.simulation.reference_rig_positions
    full = list(range(n))
    if smoke:  # a small capture, not cached
        return bc._reference_dataset(
            cfg, geo, [int(p) for p in np.linspace(0, n - 1, 8)], cache_it=False
        )
    if (
        not quick or bc.reference_cache(cfg, full).exists()
    ):  # --quick reuses a full capture if there is one
        return bc._reference_dataset(cfg, geo, full)
    return bc._reference_dataset(cfg, geo, list(range(0, n, 5)))


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 8 rig positions (not cached), 300 / 200 training samples, 3 epochs."""
    from sklearn.ensemble import RandomForestRegressor
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, WhiteKernel
    from sklearn.linear_model import LinearRegression
    from sklearn.multioutput import MultiOutputRegressor
    from sklearn.svm import SVR
    from sklearn.tree import DecisionTreeRegressor

    ds = _dataset(quick, smoke)
    quick = quick or smoke
    keep = np.all(np.isfinite(ds.features), 1)
    f, y, g = ds.features[keep], ds.rate[keep], ds.groups[keep]
    tr, va, te = split_indices(len(f), g, seed=0)
    rng = np.random.default_rng(0)
    cap = 300 if smoke else 60_000 if quick else 120_000
    big = tr if len(tr) <= cap else rng.choice(tr, cap, replace=False)
    small = rng.choice(tr, min(200 if smoke else SMALL, len(tr)), replace=False)
    y_min, y_max = y[tr].min(0), y[tr].max(0)
    yn = (y - y_min) / np.where(y_max > y_min, y_max - y_min, 1)
    figs: list[Figure] = []
    models = {
        "lr": (lambda: LinearRegression(), big),
        "dt": (lambda: DecisionTreeRegressor(min_samples_leaf=20, random_state=0), big),
        "rf": (
            lambda: RandomForestRegressor(60, min_samples_leaf=10, n_jobs=2, random_state=0),
            big[:50_000] if quick else big[:100_000],
        ),
        "svm": (
            lambda: MultiOutputRegressor(SVR(C=3.0, epsilon=0.01)),
            small[:1000] if quick else small,
        ),
        "gpr": (
            lambda: GaussianProcessRegressor(
                RBF(np.ones(1)) + WhiteKernel(1e-3), normalize_y=True, random_state=0
            ),
            small[:1000] if quick else small[:2000],
        ),
    }
    for inputs in ("3", "5", "8"):
        cols = feature_subset(ds.names, inputs)
        x = f[:, cols]
        x_min, x_max = x[tr].min(0), x[tr].max(0)
        xn = (x - x_min) / np.where(x_max > x_min, x_max - x_min, 1)
        for name, (make, idx) in models.items():
            t0 = time.perf_counter()
            m = make().fit(xn[idx], yn[idx])
            r2, rmse = r2_rmse(yn[te], m.predict(xn[te]))
            figs += [
                Figure(f"{name}_{inputs}in_r2", float(np.mean(r2))),
                Figure(f"{name}_{inputs}in_rmse_norm", float(np.mean(rmse))),
                Figure(f"{name}_{inputs}in_fit_seconds", time.perf_counter() - t0, "s"),
            ]
        t0 = time.perf_counter()
        ann = train_reference_model(
            ds,
            columns=cols,
            max_epochs=3 if smoke else 40 if quick else 150,
            lr=1e-2,
            patience=20,
            max_train_samples=2000 if smoke else 60_000 if quick else 120_000,
            threads=2,
        )
        figs += [
            Figure(f"ann_{inputs}in_r2", ann.r2),
            Figure(f"ann_{inputs}in_rmse_norm", float(ann.metrics["test"]["rmse_norm_mean"])),
            Figure(f"ann_{inputs}in_fit_seconds", time.perf_counter() - t0, "s"),
        ]
    figs.append(Figure("test_samples", float(len(te))))
    return figs
