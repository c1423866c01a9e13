"""The hemisphere reference model of 001_... (section "ANN modeling"): a small MLP from the 3-D
light-field features of a surface point to the spectral signal a Teflon reference would give at
that point, per band.

Paper -> here:

* one hidden layer of 20 neurons (the paper's empirical formula and preliminary experiment),
  tanh hidden units and a linear output (MATLAB ``fitnet``'s defaults); trained with Adam on the
  mean squared error instead of Levenberg-Marquardt (same optimum, scales to 10^6 samples);
* min-max normalised inputs *and* outputs (the paper: "Because of the scale heterogeneity of the
  data, we applied minimum-maximum normalization");
* a 70 / 15 / 15 split into training, validation and test sets, early stopping on the
  validation loss. The paper split pixels at random; when the samples carry their rig position
  (``groups``) we split whole *positions*, so the test figures are for positions the model never
  saw (a random pixel split leaks neighbouring, nearly identical pixels into the test set);
* the target is the signal *rate*: DN above the dark level per millisecond of integration. DN
  are linear in integration time, so the reference can be captured at whatever integration keeps
  the bright Teflon below saturation and still predict the DN of a plant image taken at another;
* the search-based alternative (section "Model comparison") needs the reference samples and
  feature weights: the model keeps a subsample of its training set (normalised features and
  rates) and weights from permutation importance on the validation set computed by this code
  (the paper used random-forest importance; permutation importance of the fitted model needs no
  second model and ranks the same physical dependence).

The model is saved as a JSON file (metadata: station, bands, feature names, normalisation,
metrics per band on the held-out test split, reference reflectance, dark level) with the torch
state dict (``.pt``) and the search database (``.npz``) beside it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .model import CalibrationError

__all__ = [
    "ReferenceDataset",
    "ReferenceModel",
    "train_reference_model",
    "load_reference_model",
    "split_indices",
    "r2_rmse",
]

FORMAT = "plantfuse-reference-model/1"


@dataclass
class ReferenceDataset:
    """Training samples: features (N, F) named ``names``, signal rate (N, B) in DN per ms above
    dark at ``wavelengths_nm``, the rig position of each sample (``groups``), the dark level (B,)
    in DN and the reflectance (B,) of the reference material."""

    features: np.ndarray
    names: list[str]
    rate: np.ndarray
    wavelengths_nm: np.ndarray
    groups: np.ndarray | None = None
    dark_dn: np.ndarray | None = None
    reference_reflectance: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        f, r = np.asarray(self.features), np.asarray(self.rate)
        if f.ndim != 2 or f.shape[1] != len(self.names):
            raise ValueError(f"features must be (N, {len(self.names)}), got {f.shape}")
        if r.ndim != 2 or len(r) != len(f) or r.shape[1] != len(self.wavelengths_nm):
            raise ValueError(f"rate must be ({len(f)}, {len(self.wavelengths_nm)}), got {r.shape}")
        if self.groups is not None and len(self.groups) != len(f):
            raise ValueError(f"groups must have {len(f)} entries, got {len(self.groups)}")

    def __len__(self) -> int:
        return len(self.features)

    def save_npz(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            features=self.features.astype(np.float32),
            rate=self.rate.astype(np.float32),
            names=np.array(self.names),
            wavelengths_nm=self.wavelengths_nm,
            groups=self.groups if self.groups is not None else np.zeros(0, int),
            dark_dn=self.dark_dn if self.dark_dn is not None else np.zeros(0),
            reference_reflectance=(
                self.reference_reflectance
                if self.reference_reflectance is not None
                else np.zeros(0)
            ),
            meta=np.array(json.dumps(self.meta)),
        )
        return path

    @classmethod
    def load_npz(cls, path: str | Path) -> ReferenceDataset:
        with np.load(path) as z:
            g, d, r = z["groups"], z["dark_dn"], z["reference_reflectance"]
            return cls(
                z["features"].astype(float),
                [str(n) for n in z["names"]],
                z["rate"].astype(float),
                z["wavelengths_nm"],
                g if g.size else None,
                d if d.size else None,
                r if r.size else None,
                json.loads(str(z["meta"])),
            )


def split_indices(
    n: int,
    groups: np.ndarray | None,
    fractions: tuple[float, float, float] = (0.7, 0.15, 0.15),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Train / validation / test indices: whole groups (rig positions) when there are at least
    3 of them, else single samples, shuffled with ``seed``."""
    if abs(sum(fractions) - 1.0) > 1e-9 or min(fractions) <= 0:
        raise ValueError(f"split fractions must be positive and sum to 1, got {fractions}")
    rng = np.random.default_rng(seed)
    if groups is not None and len(np.unique(groups)) >= 3:
        ug = rng.permutation(np.unique(groups))
        n_val = max(1, int(round(fractions[1] * len(ug))))
        n_test = max(1, int(round(fractions[2] * len(ug))))
        test_g, val_g = ug[:n_test], ug[n_test : n_test + n_val]
        is_test, is_val = np.isin(groups, test_g), np.isin(groups, val_g)
        idx = np.arange(n)
        return idx[~is_test & ~is_val], idx[is_val], idx[is_test]
    perm = rng.permutation(n)
    a = int(round(fractions[0] * n))
    b = a + int(round(fractions[1] * n))
    return perm[:a], perm[a:b], perm[b:]


def r2_rmse(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficient of determination and RMSE per column."""
    res = ((y_true - y_pred) ** 2).sum(0)
    tot = ((y_true - y_true.mean(0)) ** 2).sum(0)
    r2 = 1.0 - res / np.where(tot > 0, tot, np.nan)
    return r2, np.sqrt(res / len(y_true))


INFERENCE_THREADS = 1  # torch threads of ReferenceModel.predict


class _MLP(nn.Module):
    def __init__(self, n_in: int, n_hidden: int, n_out: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(n_in, n_hidden)
        self.out = nn.Linear(n_hidden, n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(torch.tanh(self.hidden(x)))


@dataclass
class ReferenceModel:
    """A trained reference model: ``predict(features)`` gives the reference signal rate (DN per ms
    above dark) per band for points with the light-field features named ``names``."""

    station_id: str
    names: list[str]
    wavelengths_nm: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray
    hidden: int
    state: dict[str, torch.Tensor]
    metrics: dict[str, Any] = field(default_factory=dict)
    dark_dn: np.ndarray | None = None
    reference_reflectance: np.ndarray | None = None
    feature_weights: np.ndarray | None = None
    database_features: np.ndarray | None = None  # normalised, (M, F)
    database_rate: np.ndarray | None = None  # (M, B)
    meta: dict[str, Any] = field(default_factory=dict)
    _net: _MLP | None = field(default=None, repr=False)
    _folded_layers: (
        tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None
    ) = field(default=None, repr=False)

    @property
    def net(self) -> _MLP:
        if self._net is None:
            net = _MLP(len(self.names), self.hidden, len(self.wavelengths_nm))
            net.load_state_dict(self.state)
            net.eval()
            self._net = net
        return self._net

    def normalise(self, features: np.ndarray) -> np.ndarray:
        f = np.asarray(features, float)
        if f.ndim != 2 or f.shape[1] != len(self.names):
            raise ValueError(
                f"features must be (N, {len(self.names)}) with columns {self.names}, got {f.shape}"
            )
        span = np.where(self.x_max > self.x_min, self.x_max - self.x_min, 1.0)
        return (f - self.x_min) / span

    def predict(
        self, features: np.ndarray, chunk: int = 1 << 16, threads: int = INFERENCE_THREADS
    ) -> np.ndarray:
        """Reference rate (N, B), DN per ms above dark; NaN rows where a feature is NaN or
        infinite. The min-max scalings of the features and of the rates are folded into the two
        layers (``W1 diag(1/span)`` on the features less ``x_min``; ``diag(span_y) W2``,
        ``span_y b2 + y_min``), so each block of ``chunk`` rows is one subtraction, two
        ``addmm`` and an in-place ``tanh``, written straight into the output; on ``threads``
        torch threads (one by default: a net this small gains little from a second core, and
        the station computer's other core is acquiring)."""
        f = np.asarray(features)
        if f.ndim != 2 or f.shape[1] != len(self.names):
            raise ValueError(
                f"features must be (N, {len(self.names)}) with columns {self.names}, got {f.shape}"
            )
        out = np.empty((len(f), len(self.wavelengths_nm)), np.float32)
        w1t, b1, w2t, b2, x0 = self._folded()
        prev = torch.get_num_threads()
        torch.set_num_threads(max(1, threads))
        try:
            with torch.inference_mode():
                for s in range(0, len(f), chunk):
                    x = torch.from_numpy(np.ascontiguousarray(f[s : s + chunk], np.float32))
                    x -= x0
                    h = torch.addmm(b1, x, w1t)
                    h.tanh_()
                    torch.addmm(b2, h, w2t, out=torch.from_numpy(out[s : s + chunk]))
        finally:
            torch.set_num_threads(prev)
        bad = ~np.isfinite(f).all(1)
        out[bad] = np.nan
        return out

    @contextmanager
    def block_threads(self, threads: int = INFERENCE_THREADS) -> Iterator[None]:
        """Torch on ``threads`` intra-op threads while :meth:`predict_into` runs blocks on
        several Python threads (each block's ``addmm`` on its caller's thread: torch's own pool
        on a loaded 2-core machine made 8,192-row blocks ~10x slower, measured)."""
        prev = torch.get_num_threads()
        torch.set_num_threads(max(1, threads))
        try:
            yield
        finally:
            torch.set_num_threads(prev)

    def predict_into(self, features: np.ndarray, out: np.ndarray) -> None:
        """:meth:`predict` of one block (n, F) into ``out`` (n, B) float32, on the calling
        thread and the torch thread count it has (for :func:`processing.correction_image.
        correct_image`, which runs blocks on several threads): the same folded layers, so the
        same numbers as :meth:`predict` to float32 rounding."""
        f = np.ascontiguousarray(features, np.float32)
        if f.ndim != 2 or f.shape[1] != len(self.names):
            raise ValueError(
                f"features must be (N, {len(self.names)}) with columns {self.names}, got {f.shape}"
            )
        if out.shape != (len(f), len(self.wavelengths_nm)) or out.dtype != np.float32:
            raise ValueError(
                f"out must be float32 {(len(f), len(self.wavelengths_nm))}, got {out.dtype} {out.shape}"
            )
        w1t, b1, w2t, b2, x0 = self._folded()
        with torch.inference_mode():
            x = torch.from_numpy(f)
            h = torch.addmm(b1, x - x0, w1t)
            h.tanh_()
            torch.addmm(b2, h, w2t, out=torch.from_numpy(out))
        # a row with a NaN or infinite feature: its sum through one small matmul is not finite
        # (an axis-1 all() over 8 columns costs ~10x more)
        out[~np.isfinite(f @ np.ones(f.shape[1], np.float32))] = np.nan

    def _folded(
        self,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The net's layers with the feature and rate scalings folded in (float32)."""
        if self._folded_layers is None:
            net = self.net
            inv = torch.from_numpy(
                (1.0 / np.where(self.x_max > self.x_min, self.x_max - self.x_min, 1.0)).astype(
                    np.float32
                )
            )
            span = torch.from_numpy((self.y_max - self.y_min).astype(np.float32))
            with torch.inference_mode():
                w1t = (net.hidden.weight * inv[None, :]).t().contiguous()
                b1 = net.hidden.bias.clone()
                w2t = (net.out.weight * span[:, None]).t().contiguous()
                b2 = net.out.bias * span + torch.from_numpy(self.y_min.astype(np.float32))
            self._folded_layers = (
                w1t,
                b1,
                w2t,
                b2,
                torch.from_numpy(self.x_min.astype(np.float32)),
            )
        return self._folded_layers

    @property
    def r2(self) -> float:
        return float(self.metrics.get("test", {}).get("r2_mean", np.nan))

    # ---------------------------------------------------------------- file
    def save(self, path: str | Path) -> Path:
        """Write ``path`` (JSON metadata), ``path.with_suffix('.pt')`` (state dict) and
        ``.npz`` (search database)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        pt, npz = path.with_suffix(".pt"), path.with_suffix(".npz")
        torch.save(self.state, pt)
        if self.database_features is not None and self.database_rate is not None:
            np.savez_compressed(
                npz,
                features=self.database_features.astype(np.float32),
                rate=self.database_rate.astype(np.float32),
            )
        meta = {
            "format": FORMAT,
            "kind": "reference_model",
            "station_id": self.station_id,
            "created_utc": self.meta.get("created_utc")
            or datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "feature_names": self.names,
            "wavelengths_nm": np.asarray(self.wavelengths_nm, float).tolist(),
            "hidden": self.hidden,
            "activation": "tanh",
            "normalisation": {
                "x_min": self.x_min.tolist(),
                "x_max": self.x_max.tolist(),
                "y_min": self.y_min.tolist(),
                "y_max": self.y_max.tolist(),
            },
            "target": "DN per ms of integration above the dark level",
            "dark_dn": None if self.dark_dn is None else np.asarray(self.dark_dn, float).tolist(),
            "reference_reflectance": (
                None
                if self.reference_reflectance is None
                else np.asarray(self.reference_reflectance, float).tolist()
            ),
            "feature_weights": None
            if self.feature_weights is None
            else np.asarray(self.feature_weights).tolist(),
            "metrics": self.metrics,
            "state_dict": pt.name,
            "search_database": npz.name if self.database_features is not None else None,
            "meta": {k: v for k, v in self.meta.items() if k != "created_utc"},
        }
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(meta, indent=2, allow_nan=True) + "\n")
        tmp.replace(path)
        return path


def load_reference_model(path: str | Path, station_id: str | None = None) -> ReferenceModel:
    """Load a model saved by :meth:`ReferenceModel.save`; refuses another station's model or a
    corrupt file with a message naming the file and field."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read reference model: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise CalibrationError(
            f"{path}: not valid JSON at line {e.lineno}, column {e.colno}: {e.msg}"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CalibrationError(
            f"{path}: field 'format' is {meta.get('format') if isinstance(meta, dict) else None!r}, "
            f"expected {FORMAT!r}"
        )
    if station_id is not None and meta.get("station_id") != station_id:
        raise CalibrationError(
            f"{path}: reference model is for station {meta.get('station_id')!r}, "
            f"not {station_id!r}; refusing to use it"
        )
    try:
        norm = meta["normalisation"]
        names = [str(n) for n in meta["feature_names"]]
        wl = np.asarray(meta["wavelengths_nm"], float)
        arr = {k: np.asarray(norm[k], float) for k in ("x_min", "x_max", "y_min", "y_max")}
        hidden = int(meta["hidden"])
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"{path}: missing or malformed field {e}") from None
    for k, n in (
        ("x_min", len(names)),
        ("x_max", len(names)),
        ("y_min", len(wl)),
        ("y_max", len(wl)),
    ):
        if arr[k].shape != (n,):
            raise CalibrationError(
                f"{path}: normalisation.{k} has {arr[k].size} values, expected {n}"
            )
    pt = path.parent / str(meta.get("state_dict", path.with_suffix(".pt").name))
    try:
        state = torch.load(pt, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as e:
        raise CalibrationError(f"{pt}: cannot load the model weights: {e}") from None
    db_f = db_r = None
    if meta.get("search_database"):
        npz = path.parent / str(meta["search_database"])
        if npz.exists():
            with np.load(npz) as z:
                db_f, db_r = z["features"], z["rate"]

    def opt(key: str) -> np.ndarray | None:
        v = meta.get(key)
        return None if v is None else np.asarray(v, float)

    model = ReferenceModel(
        str(meta["station_id"]),
        names,
        wl,
        arr["x_min"],
        arr["x_max"],
        arr["y_min"],
        arr["y_max"],
        hidden,
        state,
        dict(meta.get("metrics", {})),
        opt("dark_dn"),
        opt("reference_reflectance"),
        opt("feature_weights"),
        db_f,
        db_r,
        {**meta.get("meta", {}), "created_utc": meta.get("created_utc"), "source": str(path)},
    )
    try:
        model.net  # noqa: B018 - builds the network: a mismatched state dict fails here, not at capture time
    except RuntimeError as e:
        raise CalibrationError(f"{pt}: weights do not fit the described network: {e}") from None
    return model


# ------------------------------------------------------------------------------ training
def _minmax(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return a.min(0), a.max(0)


def _fit(
    net: nn.Module,
    train: tuple[np.ndarray, np.ndarray],
    val: tuple[np.ndarray, np.ndarray],
    seed: int,
    max_epochs: int,
    patience: int,
    batch_size: int,
    lr: float,
) -> tuple[float, int, int]:
    """Adam on the mean squared error in mini-batches (learning rate halved on a validation
    plateau), stopped ``patience`` epochs after the validation MSE last improved; ``net`` is left
    with its best epoch's weights. Returns (best validation MSE, best epoch, epochs run)."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, factor=0.5, patience=max(2, patience // 3)
    )
    xt, yt = torch.from_numpy(train[0]), torch.from_numpy(train[1])
    xv, yv = torch.from_numpy(val[0]), torch.from_numpy(val[1])
    best, best_state, best_epoch, since = np.inf, None, 0, 0
    epochs = 0
    for epoch in range(max_epochs):
        epochs += 1
        net.train()
        perm = torch.randperm(len(xt), generator=gen)
        for s in range(0, len(perm), batch_size):
            b = perm[s : s + batch_size]
            opt.zero_grad(set_to_none=True)
            loss = torch.mean((net(xt[b]) - yt[b]) ** 2)
            loss.backward()
            opt.step()
        net.eval()
        with torch.inference_mode():
            v = float(torch.mean((net(xv) - yv) ** 2))
        sched.step(v)
        if v < best * (1 - 1e-4):
            best, best_epoch, since = v, epoch, 0
            best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
        else:
            since += 1
            if since >= patience:
                break
    assert best_state is not None
    net.load_state_dict(best_state)
    net.eval()
    return float(best), best_epoch, epochs


def _predict(net: nn.Module, xn: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return net(torch.from_numpy(xn)).numpy().astype(float)


def _split_metrics(
    net: nn.Module,
    xn: np.ndarray,
    yn: np.ndarray,
    rate: np.ndarray,
    ys: np.ndarray,
    y_min: np.ndarray,
) -> dict[str, Any]:
    """R^2 and RMSE per band on one split, normalised and in DN/ms."""
    p_n = _predict(net, xn)
    r2, rmse_n = r2_rmse(yn.astype(float), p_n)
    _, rmse = r2_rmse(rate, p_n * ys + y_min)
    return {
        "r2_per_band": r2.tolist(),
        "rmse_per_band": rmse.tolist(),
        "rmse_norm_per_band": rmse_n.tolist(),
        "r2_mean": float(np.nanmean(r2)),
        "rmse_norm_mean": float(np.mean(rmse_n)),
        "rmse_unit": "DN/ms",
    }


def _permutation_importance(
    net: nn.Module, xva: np.ndarray, yva: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Per feature, how much the validation MSE grows when that feature's column is shuffled (>= 0)."""
    base = float(np.mean((_predict(net, xva) - yva) ** 2))
    imp = np.zeros(xva.shape[1])
    xva = xva.copy()
    for j in range(xva.shape[1]):
        col = xva[:, j].copy()
        xva[:, j] = col[rng.permutation(len(col))]
        with torch.inference_mode():
            imp[j] = (
                float(torch.mean((net(torch.from_numpy(xva)) - torch.from_numpy(yva)) ** 2)) - base
            )
        xva[:, j] = col
    return np.clip(imp, 0.0, None)


def train_reference_model(
    ds: ReferenceDataset,
    station_id: str = "",
    hidden: int = 20,
    seed: int = 0,
    max_epochs: int = 300,
    patience: int = 20,
    batch_size: int = 2048,
    lr: float = 3e-3,
    columns: list[int] | None = None,
    max_train_samples: int | None = None,
    database_samples: int = 200_000,
    threads: int = 1,
) -> ReferenceModel:
    """Fit the reference MLP on ``ds`` (rows with NaN are dropped): 70/15/15 split by rig
    position, early stopping on the validation MSE (best epoch kept), metrics per band on the
    test split. Deterministic for a given ``seed`` on CPU."""
    feats = np.asarray(ds.features, float)
    rate = np.asarray(ds.rate, float)
    names = list(ds.names)
    if columns is not None:
        feats, names = feats[:, columns], [names[c] for c in columns]
    keep = np.all(np.isfinite(feats), 1) & np.all(np.isfinite(rate), 1)
    groups = None if ds.groups is None else np.asarray(ds.groups)[keep]
    feats, rate = feats[keep], rate[keep]
    if len(feats) < 50:
        raise CalibrationError(
            f"only {len(feats)} valid reference samples; need at least 50 to train"
        )
    tr, va, te = split_indices(len(feats), groups, seed=seed)
    if min(len(tr), len(va), len(te)) == 0:
        raise CalibrationError(
            f"split left an empty set (train {len(tr)}, validation {len(va)}, test {len(te)})"
        )
    rng = np.random.default_rng(seed)
    if max_train_samples is not None and len(tr) > max_train_samples:
        tr = np.sort(rng.choice(tr, max_train_samples, replace=False))
    x_min, x_max = _minmax(feats[tr])
    y_min, y_max = _minmax(rate[tr])
    xs = np.where(x_max > x_min, x_max - x_min, 1.0)
    ys = np.where(y_max > y_min, y_max - y_min, 1.0)
    xn = ((feats - x_min) / xs).astype(np.float32)
    yn = ((rate - y_min) / ys).astype(np.float32)

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads))
    try:
        torch.manual_seed(seed)
        net = _MLP(len(names), hidden, rate.shape[1])
        best, best_epoch, epochs = _fit(
            net, (xn[tr], yn[tr]), (xn[va], yn[va]), seed, max_epochs, patience, batch_size, lr
        )
        metrics: dict[str, Any] = {
            "epochs": epochs,
            "best_epoch": best_epoch,
            "best_val_mse_norm": best,
            "split": "rig position"
            if groups is not None and len(np.unique(groups)) >= 3
            else "sample",
            "samples": {"train": int(len(tr)), "validation": int(len(va)), "test": int(len(te))},
        }
        for name, idx in (("validation", va), ("test", te)):
            metrics[name] = _split_metrics(net, xn[idx], yn[idx], rate[idx], ys, y_min)
        if groups is not None:
            metrics["test_positions"] = sorted(int(g) for g in np.unique(groups[te]))
        # permutation importance on the validation set: weights for the search-based method
        imp = _permutation_importance(net, xn[va], yn[va], rng)
        weights = imp / imp.max() if imp.max() > 0 else np.ones(len(names))
        metrics["permutation_importance"] = dict(zip(names, imp.tolist()))
        state = {k: t.detach().clone() for k, t in net.state_dict().items()}
    finally:
        torch.set_num_threads(prev_threads)

    db = (
        tr
        if len(tr) <= database_samples
        else np.sort(rng.choice(tr, database_samples, replace=False))
    )
    model = ReferenceModel(
        station_id,
        names,
        np.asarray(ds.wavelengths_nm, float),
        x_min,
        x_max,
        y_min,
        y_max,
        hidden,
        state,
        metrics,
        ds.dark_dn,
        ds.reference_reflectance,
        weights,
        xn[db].astype(np.float32),
        rate[db].astype(np.float32),
        {
            "seed": seed,
            "lr": lr,
            "batch_size": batch_size,
            "patience": patience,
            "max_epochs": max_epochs,
            **ds.meta,
        },
    )
    model._net = net
    return model
