"""What makes a simulated pushbroom spectrograph a real one.

Each effect has its switch (a value of 0 turns it off) in ``simulation.imperfections.line_camera``
and ``simulation.ideal: true`` turns all off. Sizes follow what the makers of imaging
spectrographs state and what OpenHSI / Specim calibration procedures correct:

* **smile**: the band centre shifts with the across-track pixel, a parabola reaching
  ``smile_nm`` at the line's ends (1-2 bands of a 1-nm-per-band spectrograph; stated in nm so a
  test camera with fewer, wider bands keeps a physical smile);
* **keystone**: the across-track position shifts with the band, linear in the band and in the
  distance from the optical centre, ``keystone_px`` pixels at the corners of the frame (~0.5 px);
* **gain non-uniformity** (PRNU): a per-pixel gain, 1 + ``prnu`` x N(0, 1) (~1 %);
* **dark signal non-uniformity** (DSNU): a per-pixel dark offset, ``dsnu_dn`` x N(0, 1);
* **dark current**: ``dark_current_dn_per_ms`` per ms of integration, per-pixel spread
  ``dark_current_spread``, growing with sensor temperature (doubling every
  ``dark_doubling_k`` kelvin) as the sensor warms by ``warmup_k`` over ``warmup_s``;
* **hot and dead pixels**: fractions of the frame; hot ones add ``hot_dn``, dead ones give the
  dark level only.

The sim renders the spectrograph's ideal image first and then applies the optics (smile,
keystone: resampling the image at the distorted band and pixel coordinates) and the sensor
(gain, dark); :func:`true_smile_px` and :func:`true_keystone_px` are the truth the measurement
in :mod:`calibration.spectral` is scored against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _axes(pixels: int, bands: int) -> tuple[np.ndarray, np.ndarray]:
    v = (np.arange(pixels) - (pixels - 1) / 2) / ((pixels - 1) / 2)  # -1 .. 1 across the line
    b = (np.arange(bands) - (bands - 1) / 2) / max((bands - 1) / 2, 1)  # -1 .. 1 across the bands
    return v, b


def true_smile_px(smile_px: float, pixels: int) -> np.ndarray:
    """Band-centre shift (bands) per across-track pixel: ``smile_px`` x v^2."""
    v, _ = _axes(pixels, 2)
    return smile_px * v**2


def true_keystone_px(keystone_px: float, pixels: int, bands: int) -> np.ndarray:
    """Across-track shift (pixels) per (pixel, band): ``keystone_px`` x v x b."""
    v, b = _axes(pixels, bands)
    return keystone_px * v[:, None] * b[None, :]


def _bilinear_taps(
    shape: tuple[int, int], smile_px: float, keystone_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices (4, n) and weights (4, n) of bilinear sampling at the distorted coordinates
    (the same for every line, so computed once: the sim keeps up with the line rate)."""
    p, nb = shape
    vv, bb = np.meshgrid(
        np.arange(p, dtype=np.float64), np.arange(nb, dtype=np.float64), indexing="ij"
    )
    bb = np.clip(bb + true_smile_px(smile_px, p)[:, None], 0, nb - 1)
    vv = np.clip(vv + true_keystone_px(keystone_px, p, nb), 0, p - 1)
    v0 = np.minimum(np.floor(vv).astype(int), p - 2) if p > 1 else np.zeros_like(vv, int)
    b0 = np.minimum(np.floor(bb).astype(int), nb - 2) if nb > 1 else np.zeros_like(bb, int)
    fv, fb = vv - v0, bb - b0
    v1, b1 = np.minimum(v0 + 1, p - 1), np.minimum(b0 + 1, nb - 1)
    idx = np.stack([v0 * nb + b0, v0 * nb + b1, v1 * nb + b0, v1 * nb + b1]).reshape(4, -1)
    w = (
        np.stack([(1 - fv) * (1 - fb), (1 - fv) * fb, fv * (1 - fb), fv * fb])
        .reshape(4, -1)
        .astype(np.float32)
    )
    return idx, w


def _recording_taps(
    shape: tuple[int, int], smile_px: float, keystone_px: float, gain: np.ndarray, dead: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per output pixel, the four flat indices (n, 4) int32 and weights (n, 4) float32 of the
    bilinear taps of :func:`_bilinear_taps` times that pixel's gain (0 if dead); with neither
    smile nor keystone, the pixel itself with its gain."""
    n = shape[0] * shape[1]
    g = np.where(dead, 0.0, gain).astype(np.float32).reshape(-1)
    if smile_px == 0 and keystone_px == 0:
        idx = np.repeat(np.arange(n, dtype=np.int32)[:, None], 4, axis=1)
        w = np.zeros((n, 4), np.float32)
        w[:, 0] = g
        return idx, w
    idx64, w4 = _bilinear_taps(shape, smile_px, keystone_px)
    idx = np.ascontiguousarray(idx64.T, dtype=np.int32)
    w = np.ascontiguousarray((w4 * g[None, :]).T, dtype=np.float32)
    return idx, w


class _DarkSignal:
    """The dark level of a simulated sensor, shared by the line and area models (their dataclass
    fields): offset + DSNU + dark current growing with the integration and doubling every
    ``dark_doubling_k`` kelvin of the sensor's warm-up, hot pixels ``hot_dn`` above."""

    dsnu_dn: np.ndarray
    dark_rate: np.ndarray  # DN per ms at the start temperature
    hot: np.ndarray
    hot_dn: float
    warmup_k: float
    warmup_s: float
    dark_doubling_k: float

    def temperature_rise_k(self, t_s: float) -> float:
        """Sensor temperature above its start, ``t_s`` seconds into the session (exponential warm-up)."""
        if self.warmup_k == 0:
            return 0.0
        return float(self.warmup_k * (1.0 - np.exp(-max(t_s, 0.0) / self.warmup_s)))

    def dark_dn(self, base_dn: float, integration_ms: float, t_s: float) -> np.ndarray:
        """Expected dark level in DN (the sensor's shape) at session time ``t_s``: the part that
        does not change with time (offset, DSNU, hot pixels) is summed once per ``base_dn``,
        so a line costs one multiply-add (this runs at the camera's line rate)."""
        dark = self._dark_static(float(base_dn)) + self.dark_rate * np.float32(
            self.dark_current_ms(integration_ms, t_s)
        )
        return dark.astype(np.float32, copy=False)

    def dark_current_ms(self, integration_ms: float, t_s: float) -> float:
        """The integration time the dark rate is multiplied by at ``t_s``: ``integration_ms``
        x 2^(temperature rise / ``dark_doubling_k``)."""
        return integration_ms * 2.0 ** (self.temperature_rise_k(t_s) / self.dark_doubling_k)

    def _dark_static(self, base_dn: float) -> np.ndarray:
        """``base_dn`` + DSNU + ``hot_dn`` on the hot pixels (float32, read-only, cached)."""
        cache: dict[float, np.ndarray] = self.__dict__.setdefault("_dark_cache", {})
        static = cache.get(base_dn)
        if static is None:
            static = (np.float32(base_dn) + self.dsnu_dn).astype(np.float32)
            static[self.hot] += np.float32(self.hot_dn)
            static.setflags(write=False)
            cache[base_dn] = static
        return static


@dataclass
class LineSensorModel(_DarkSignal):
    """The per-pixel state of one simulated line sensor (drawn once per camera)."""

    smile_px: float
    keystone_px: float
    gain: np.ndarray  # (pixels, bands)
    dsnu_dn: np.ndarray  # (pixels, bands)
    dark_rate: np.ndarray  # (pixels, bands) DN per ms at the start temperature
    hot: np.ndarray  # (pixels, bands) bool
    dead: np.ndarray  # (pixels, bands) bool
    hot_dn: float
    warmup_k: float
    warmup_s: float
    dark_doubling_k: float
    _taps: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def draw(
        cls,
        settings,
        pixels: int,
        bands: int,
        rng: np.random.Generator,
        ideal: bool = False,
        band_step_nm: float = 1.0,
    ) -> LineSensorModel:
        s = settings
        shape = (pixels, bands)
        gain = 1.0 + s.prnu * rng.standard_normal(shape)
        dsnu = s.dsnu_dn * rng.standard_normal(shape)
        dark_rate = s.dark_current_dn_per_ms * np.exp(
            s.dark_current_spread * rng.standard_normal(shape)
        )
        u = rng.random(shape)
        hot = u < s.hot_pixel_fraction
        dead = (u >= s.hot_pixel_fraction) & (u < s.hot_pixel_fraction + s.dead_pixel_fraction)
        if ideal:
            return cls(
                0.0,
                0.0,
                np.ones(shape),
                np.zeros(shape),
                np.zeros(shape),
                np.zeros(shape, bool),
                np.zeros(shape, bool),
                0.0,
                0.0,
                1.0,
                1.0,
            )
        return cls(
            s.smile_nm / band_step_nm,
            s.keystone_px,
            gain.astype(np.float32),
            dsnu.astype(np.float32),
            dark_rate.astype(np.float32),
            hot,
            dead,
            s.hot_dn,
            s.warmup_k,
            s.warmup_s,
            s.dark_doubling_k,
        )

    @property
    def pixels(self) -> int:
        return self.gain.shape[0]

    @property
    def bands(self) -> int:
        return self.gain.shape[1]

    def optics(self, image: np.ndarray) -> np.ndarray:
        """Smile and keystone applied to an ideal (pixels, bands) image: pixel ``v`` in band ``b``
        records the ideal image at band ``b + smile(v)`` and pixel ``v + keystone(v, b)``."""
        if self.smile_px == 0 and self.keystone_px == 0:
            return image
        if self._taps is None:
            self._taps = _bilinear_taps(image.shape, self.smile_px, self.keystone_px)
        idx, w = self._taps
        flat = image.reshape(-1)
        return (flat[idx] * w).sum(0).reshape(image.shape).astype(np.float32)

    def response(self, image: np.ndarray) -> np.ndarray:
        """Per-pixel gain (dead pixels: none) applied to the signal above dark."""
        out = image * self.gain
        out[self.dead] = 0.0
        return out

    def recording_taps(self) -> tuple[np.ndarray, np.ndarray]:
        """The smile/keystone taps with the gains folded in (:func:`_recording_taps`), built
        once per sensor: what :meth:`record` applies to every line."""
        taps = self.__dict__.get("_recording_taps")
        if taps is None:
            taps = _recording_taps(
                self.gain.shape, self.smile_px, self.keystone_px, self.gain, self.dead
            )
            for a in taps:
                a.setflags(write=False)
            self.__dict__["_recording_taps"] = taps
        return taps

    def record(self, image: np.ndarray) -> np.ndarray:
        """``response(optics(image))`` as one sparse product (four taps per pixel, the gain
        folded into their weights), equal to the two steps up to float32 rounding."""
        if image.shape != self.gain.shape:
            raise ValueError(f"image shape {image.shape}: this sensor is {self.gain.shape}")
        if self.smile_px == 0 and self.keystone_px == 0:  # an ideal spectrograph: gains only
            return self.response(self.optics(image))
        op = self.__dict__.get("_record_op")
        if op is None:
            import scipy.sparse

            idx, w = self.recording_taps()
            n = idx.shape[0]
            indptr = np.arange(0, 4 * n + 1, 4, dtype=np.int32)
            op = scipy.sparse.csr_matrix((w.reshape(-1), idx.reshape(-1), indptr), shape=(n, n))
            self.__dict__["_record_op"] = op
        flat = np.ascontiguousarray(image, dtype=np.float32).reshape(-1)
        return np.asarray(op @ flat, np.float32).reshape(image.shape)


@dataclass
class AreaDarkModel(_DarkSignal):
    """The dark signal of a simulated snapshot (mosaic) sensor, per pixel and band (drawn once per
    camera; ``settings`` is ``simulation.imperfections.snapshot_camera``, every effect off at 0):
    the offset's non-uniformity (DSNU, ``dsnu_dn`` x N(0, 1)), dark current (``dark_current_dn_per_ms``
    per ms of integration with a log-normal per-pixel spread, doubling every ``dark_doubling_k``
    kelvin as the sensor warms by ``warmup_k`` over ``warmup_s``) and hot pixels (``hot_dn`` more).
    This is what a capture's own dark frames measure and a per-band dark level cannot."""

    dsnu_dn: np.ndarray  # (rows, cols, bands)
    dark_rate: np.ndarray  # (rows, cols, bands) DN per ms at the start temperature
    hot: np.ndarray  # (rows, cols, bands) bool
    hot_dn: float
    warmup_k: float
    warmup_s: float
    dark_doubling_k: float

    @classmethod
    def draw(
        cls, settings, shape: tuple[int, int, int], rng: np.random.Generator, ideal: bool = False
    ) -> AreaDarkModel:
        s = settings
        if ideal or s is None:
            z = np.zeros(shape, np.float32)
            return cls(z, z, np.zeros(shape, bool), 0.0, 0.0, 1.0, 1.0)
        dsnu = (s.dsnu_dn * rng.standard_normal(shape)).astype(np.float32)
        rate = (
            s.dark_current_dn_per_ms * np.exp(s.dark_current_spread * rng.standard_normal(shape))
        ).astype(np.float32)
        hot = rng.random(shape) < s.hot_pixel_fraction
        return cls(
            dsnu,
            rate,
            hot,
            float(s.hot_dn),
            float(s.warmup_k),
            float(s.warmup_s),
            float(s.dark_doubling_k),
        )


# ------------------------------------------------------------------------------ calibration sources
# relative intensities of the lamp's lines (a pen-ray Hg/Ar lamp seen through a diffuser)
_LINE_STRENGTH = (0.6, 1.0, 0.9, 0.5, 0.5, 0.8, 0.9, 0.6, 0.5, 0.4)


def source_image(
    name: str, pixels: int, wavelengths_nm: np.ndarray, full_scale_dn: float
) -> np.ndarray:
    """Ideal spectrograph image (pixels, bands), DN above dark, of a calibration source filling
    the slit: ``hg_ar`` (a diffuser lit by an Hg/Ar lamp: emission lines of 2.5 nm FWHM at the
    wavelengths of :data:`drivers.reference_materials.HG_AR_LINES_NM`), ``flat`` (a diffuser lit by a
    halogen lamp) or ``comb`` (the halogen behind a comb of 1.5-px slots every 48 px)."""
    from drivers.reference_materials import HG_AR_LINES_NM

    from .spectra import blackbody_shape, silicon_response

    wl = np.asarray(wavelengths_nm, float)
    v = (np.arange(pixels) - (pixels - 1) / 2) / max((pixels - 1) / 2, 1)
    vignetting = 1.0 - 0.2 * v**2
    if name == "hg_ar":
        sigma = 2.5 / 2.3548
        spec = sum(
            a * np.exp(-0.5 * ((wl - line) / sigma) ** 2)
            for a, line in zip(_LINE_STRENGTH, HG_AR_LINES_NM)
        )
        spec = spec * silicon_response(wl)
        img = vignetting[:, None] * spec[None, :]
    elif name == "flat":
        spec = blackbody_shape(wl, 3000.0) * silicon_response(wl)
        img = vignetting[:, None] * spec[None, :]
    elif name == "comb":
        x = np.arange(pixels, dtype=float)
        centres = np.arange(24.0, pixels - 12, 48.0)
        comb = sum(np.exp(-0.5 * ((x - c) / 0.75) ** 2) for c in centres)
        spec = blackbody_shape(wl, 3000.0) * silicon_response(wl)
        img = (vignetting * (0.02 + comb))[:, None] * spec[None, :]
    else:
        raise ValueError(f"unknown calibration source {name!r}: hg_ar, flat or comb")
    return (img * (full_scale_dn / max(img.max(), 1e-12))).astype(np.float32)


# ------------------------------------------------------------------------------ depth sensors
class DepthNoiseModel:
    """Depth errors of a ToF or RGB-D sensor beyond independent Gaussian noise;
    ``settings`` is ``simulation.imperfections.depth``, every effect off at 0:

    * **temporally correlated noise** (both): the per-pixel noise is an AR(1) process from frame
      to frame with correlation ``temporal_correlation``, so averaging N frames reduces its
      variance by less than N (by N / (1 + 2 sum_k (1 - k/N) rho^k));
    * **amplitude-dependent noise** (ToF): sigma grows as 1 / sqrt(amplitude) below the amplitude
      of a 50 % surface at 0.7 m (dark leaves are noisier), capped at ``max_noise_gain``;
    * **distance-dependent systematic error** (ToF "wiggling"): ``wiggle_mm`` x sin(2 pi z /
      ``wiggle_period_mm``);
    * **multipath** (ToF): concave parts read farther, by ``multipath_gain`` times how far a pixel
      lies behind its neighbourhood's mean depth (a 9 x 9 box), at most ``multipath_max_mm``;
    * **flying pixels** (ToF): a pixel whose 3 x 3 neighbourhood spans a depth jump of more than
      ``edge_jump_mm`` mixes fore- and background, with probability ``flying_pixel_probability``;
    * **disparity-domain noise** (RGB-D): depth is quantised in disparity (``disparity_subpixel`` px
      at focal length fx and baseline ``baseline_mm``), so the error grows as z^2;
    * **holes at edges** (RGB-D): pixels at such jumps are invalid with probability
      ``edge_hole_probability``.
    """

    def __init__(
        self,
        settings,
        modality: str,
        fx: float,
        rng: np.random.Generator,
        reference_amplitude: float,
        ideal: bool = False,
    ) -> None:
        self.s = settings
        self.modality = modality
        self.fx = fx
        self.rng = rng
        self.a_ref = reference_amplitude
        self.ideal = ideal
        self._state: np.ndarray | None = None

    def unit_noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """N(0, 1) per pixel, AR(1)-correlated from one call (frame) to the next."""
        e = self.rng.standard_normal(shape)
        rho = 0.0 if self.ideal else float(self.s.temporal_correlation)
        if rho == 0 or self._state is None or self._state.shape != shape:
            self._state = e
        else:  # rho * state + sqrt(1 - rho^2) * e, in place (the same values, no temporaries)
            e *= np.sqrt(1 - rho**2)
            self._state *= rho
            self._state += e
        return self._state

    def sigma_gain(self, amplitude: np.ndarray | None) -> np.ndarray | float:
        if self.ideal or self.modality != "tof" or amplitude is None or not self.s.amplitude_noise:
            return 1.0
        gain = np.sqrt(self.a_ref / np.maximum(amplitude, 1e-6))
        return np.clip(gain, 1.0, self.s.max_noise_gain)

    @staticmethod
    def _edges(z: np.ndarray, jump_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from scipy import ndimage

        zf = np.where(np.isfinite(z), z, np.nan)
        hi = ndimage.maximum_filter(np.nan_to_num(zf, nan=-np.inf), size=3)
        lo = ndimage.minimum_filter(np.nan_to_num(zf, nan=np.inf), size=3)
        edge = np.isfinite(z) & np.isfinite(hi) & np.isfinite(lo) & (hi - lo > jump_mm)
        return edge, lo, hi

    def systematic(self, z: np.ndarray) -> np.ndarray:
        """Deterministic bias (mm) of the clean depth: wiggling and multipath (ToF)."""
        if self.ideal or self.modality != "tof":
            return np.zeros_like(z)
        s = self.s
        bias = (
            s.wiggle_mm * np.sin(2 * np.pi * np.nan_to_num(z) / s.wiggle_period_mm)
            if s.wiggle_mm
            else 0.0
        )
        if s.multipath_gain:
            from scipy import ndimage

            finite = np.isfinite(z)
            num = ndimage.uniform_filter(np.where(finite, z, 0.0), 9)
            den = ndimage.uniform_filter(finite.astype(float), 9)
            mean = num / np.maximum(den, 1e-9)
            behind = np.clip(np.nan_to_num(z - mean), 0, None)
            bias = bias + np.minimum(s.multipath_gain * behind, s.multipath_max_mm)
        return np.where(np.isfinite(z), bias, 0.0)

    def edge_map(self, z_clean: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The depth jumps of the clean depth that :meth:`edges` acts on (edge mask, 3 x 3
        minimum and maximum), or None when none can act; a function of the clean depth
        alone, so a sensor looking at a still scene computes it once for all its frames."""
        if self.ideal:
            return None
        edge, lo, hi = self._edges(z_clean, self.s.edge_jump_mm)
        return (edge, lo, hi) if edge.any() else None

    def edges(self, z_clean: np.ndarray, z_noisy: np.ndarray) -> np.ndarray:
        """Flying pixels (ToF) or holes (RGB-D) at depth jumps of the clean depth."""
        return self.apply_edges(self.edge_map(z_clean), z_noisy)

    def apply_edges(
        self, edge_map: tuple[np.ndarray, np.ndarray, np.ndarray] | None, z_noisy: np.ndarray
    ) -> np.ndarray:
        """:meth:`edges` with the clean depth's :meth:`edge_map` already computed."""
        if self.ideal or edge_map is None:
            return z_noisy
        edge, lo, hi = edge_map
        if self.modality == "tof" and self.s.flying_pixel_probability:
            fly = edge & (self.rng.random(edge.shape) < self.s.flying_pixel_probability)
            w = self.rng.random(edge.shape)
            # lo/hi are infinite off the edges (a window with no return); only edge pixels are kept
            with np.errstate(invalid="ignore"):
                return np.where(fly, lo + w * (hi - lo), z_noisy)
        if self.modality == "rgbd" and self.s.edge_hole_probability:
            hole = edge & (self.rng.random(edge.shape) < self.s.edge_hole_probability)
            return np.where(hole, np.nan, z_noisy)
        return z_noisy

    def quantise(self, z: np.ndarray) -> np.ndarray:
        """RGB-D: depth from quantised disparity."""
        if self.ideal or self.modality != "rgbd" or not self.s.disparity_subpixel:
            return z
        fb = self.fx * self.s.baseline_mm
        # in place on one array (a full frame per call): z <= 0 or NaN gives a disparity that
        # is not finite or not positive, so it ends NaN as a masked input would
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.divide(fb, z)
            q /= self.s.disparity_subpixel
            np.round(q, out=q)
            q *= self.s.disparity_subpixel
            ok = np.isfinite(q) & (q > 0)
            np.divide(fb, q, out=q)
        q[~ok] = np.nan
        return q


# ------------------------------------------------------------------------------ lamps
@dataclass(frozen=True)
class LampBehaviour:
    """A halogen lamp's output relative to its steady, new-lamp value;
    ``settings`` is ``simulation.imperfections.lamps``:

    * **warm-up**: ``1 - warmup_fraction e^(-tau / warmup_tau_s) - drift_fraction e^(-tau / drift_tau_s)``,
      ``tau`` the time since switch-on (the filament in a fraction of a second, the bulb wall,
      reflector and housing over minutes);
    * **mains flicker**: ``1 + flicker_depth cos(2 pi (2 mains_hz) t)``, averaged over the exposure
      (an integration of a whole number of half mains periods sees none of it);
    * **ageing**: ``1 - ageing_per_100h (hours on) / 100``.
    """

    warmup_fraction: float = 0.0
    warmup_tau_s: float = 0.4
    drift_fraction: float = 0.0
    drift_tau_s: float = 150.0
    flicker_depth: float = 0.0
    mains_hz: float = 50.0
    ageing_per_100h: float = 0.0
    hours: float = 0.0

    @classmethod
    def from_settings(cls, s, ideal: bool = False) -> LampBehaviour:
        if ideal or s is None:
            return cls()
        return cls(
            s.warmup_fraction,
            s.warmup_tau_s,
            s.drift_fraction,
            s.drift_tau_s,
            s.flicker_depth,
            s.mains_hz,
            s.ageing_per_100h,
            s.hours,
        )

    def warmup(self, since_on_s: float | None) -> float:
        if since_on_s is None:  # switched on long ago (or set on directly by a test helper)
            return 1.0
        tau = max(since_on_s, 0.0)
        return float(
            1.0
            - self.warmup_fraction * np.exp(-tau / self.warmup_tau_s)
            - self.drift_fraction * np.exp(-tau / self.drift_tau_s)
        )

    def flicker(self, t0: float, t1: float) -> float:
        """Mean of ``1 + depth cos(w t)`` over [t0, t1] (the instantaneous value when t1 == t0)."""
        if not self.flicker_depth:
            return 1.0
        w = 2 * np.pi * 2 * self.mains_hz
        if t1 - t0 < 1e-9:
            return float(1.0 + self.flicker_depth * np.cos(w * t0))
        return float(1.0 + self.flicker_depth * (np.sin(w * t1) - np.sin(w * t0)) / (w * (t1 - t0)))

    def ageing(self, hours_on: float) -> float:
        return float(max(0.0, 1.0 - self.ageing_per_100h * (self.hours + hours_on) / 100.0))

    def output(self, t0: float, t1: float, on_since: float | None, hours_on: float = 0.0) -> float:
        mid = 0.5 * (t0 + t1)
        return (
            self.warmup(None if on_since is None else mid - on_since)
            * self.flicker(t0, t1)
            * self.ageing(hours_on)
        )
