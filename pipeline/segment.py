"""Fruit/background colour segmentation by Fisher's linear discriminant (as in the thesis).

A model projects each pixel's feature vector ``x`` (computed from its colour) onto
``w = Sw⁻¹ (m_fruit − m_background)`` and calls the pixel fruit when ``wᵀx ≥ threshold``.
The threshold is picked automatically from the two projected class histograms as the point
that minimises the Bayes error ``P_f · P(y < t | fruit) + (1 − P_f) · P(y ≥ t | background)``
with a chosen fruit prior ``P_f`` (0.5 by default, i.e. the point where the miss rate plus
the false-alarm rate is smallest; ``prior_fruit=None`` uses the class frequencies of the
training pixels).

Feature spaces (all keep LDA's linear form in the feature vector):

``rgb``        (R, G, B) / 255 — the thesis's space.
``nrgb``       normalised chromaticity r = R/S, g = G/S and intensity S/765 (S = R+G+B).
``ohta``       Ohta's I1 = (R+G+B)/3, I2 = (R−B)/2, I3 = (2G−R−B)/4, / 255.
``logchroma``  log((R+1)/(G+1)), log((B+1)/(G+1)), log((S+3)/3) / 4 — shading-invariant
               chromaticity, which helps fruit in deep shadow.
``quad``       (R, G, B) and their squares and pairwise products (9 features) / 255.
``quadlog``    ``logchroma`` plus its squares and products (9 features).
``quadmix``    (R, G, B)/255 and the two log-chromaticities, with squares and products (20).

Whatever the space, :func:`segment` costs one table look-up per pixel: the model is baked
into a 64³ look-up table over the 6 high bits of B, G and R.

A model file is small JSON (see :func:`save_model`); :func:`load_model` with no path returns
the shipped default ``configs/detector-default.json``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import CitrusmapError

MODEL_FORMAT = "citrusmap-detector-lda"
MODEL_VERSION = 1
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_MODEL_PATH = CONFIG_DIR / "detector-default.json"
LUT_BITS = 6  # 64 levels per channel: one look-up per pixel, 256 KiB table


class DetectorModelError(CitrusmapError):
    """A detector model file is missing, unreadable or inconsistent."""


# --------------------------------------------------------------------------------------------
# feature spaces
# --------------------------------------------------------------------------------------------

def _rgb(bgr):
    return bgr[:, ::-1] / 255.0


def _nrgb(bgr):
    s = bgr.sum(axis=1, keepdims=True) + 1e-6
    return np.column_stack([bgr[:, 2:3] / s, bgr[:, 1:2] / s, s / 765.0])


def _ohta(bgr):
    b, g, r = bgr[:, 0], bgr[:, 1], bgr[:, 2]
    return np.column_stack([(r + g + b) / 3.0, (r - b) / 2.0, (2 * g - r - b) / 4.0]) / 255.0


def _logchroma(bgr):
    b, g, r = bgr[:, 0] + 1.0, bgr[:, 1] + 1.0, bgr[:, 2] + 1.0
    return np.column_stack([np.log(r / g), np.log(b / g), np.log((r + g + b) / 3.0) / 4.0])


def _quadratic(f):
    i, j = np.triu_indices(f.shape[1])
    return np.column_stack([f, f[:, i] * f[:, j]])


FEATURE_SPACES = {
    "rgb": _rgb,
    "nrgb": _nrgb,
    "ohta": _ohta,
    "logchroma": _logchroma,
    "quad": lambda bgr: _quadratic(_rgb(bgr)),
    "quadlog": lambda bgr: _quadratic(_logchroma(bgr)),
    "quadmix": lambda bgr: _quadratic(np.column_stack([_rgb(bgr), _logchroma(bgr)[:, :2]])),
}


def features(bgr_pixels: np.ndarray, feature_space: str) -> np.ndarray:
    """Feature vectors of pixels.

    Parameters
    ----------
    bgr_pixels : (N, 3) BGR colours, 0–255 (any numeric dtype).
    feature_space : a key of :data:`FEATURE_SPACES`.

    Returns
    -------
    (N, k) float64 features.
    """
    if feature_space not in FEATURE_SPACES:
        raise DetectorModelError(
            f"unknown feature space '{feature_space}', expected one of {sorted(FEATURE_SPACES)}")
    return FEATURE_SPACES[feature_space](np.asarray(bgr_pixels, np.float64).reshape(-1, 3))


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------

@dataclass
class LDAModel:
    """A trained Fisher discriminant for fruit pixels.

    Attributes
    ----------
    feature_space : name of the feature space.
    w : (k,) unit projection direction, ``Sw⁻¹ (m_fruit − m_background)`` normalised.
    threshold : pixels with ``wᵀx ≥ threshold`` are fruit.
    mean_fruit, mean_background : (k,) class means in feature space.
    cov_fruit, cov_background : (k, k) class covariances.
    n_fruit, n_background : number of training pixels per class.
    prior_fruit : fruit prior used for the threshold (None = class frequencies).
    projected : per-class mean/std of the projection and the training error rates.
    training : free-form provenance (recipe, images, parameters).
    region_max_green_red : optional region-level colour bound: the largest median G/R (8-bit
        values) of a training fruit's pixels, plus a margin; a detection whose fruit pixels have a
        larger median is not a fruit (yellow leaves).  None = no such bound (file key absent).
    verifier : optional :class:`pipeline.verify.Verifier` that checks each detection as a whole
        (file key ``verifier``); None = none.
    """

    feature_space: str
    w: np.ndarray
    threshold: float
    mean_fruit: np.ndarray
    mean_background: np.ndarray
    cov_fruit: np.ndarray
    cov_background: np.ndarray
    n_fruit: int
    n_background: int
    prior_fruit: float | None = 0.5
    projected: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)
    region_max_green_red: float | None = None
    verifier: object | None = None
    _lut: np.ndarray | None = field(default=None, repr=False, compare=False)
    _score_lut: np.ndarray | None = field(default=None, repr=False, compare=False)

    def project(self, bgr_pixels: np.ndarray) -> np.ndarray:
        """(N,) projections ``wᵀx`` of (N,3) BGR pixels."""
        return features(bgr_pixels, self.feature_space) @ self.w

    def lut(self) -> np.ndarray:
        """(64³,) uint8 table, index ``(B>>2)<<12 | (G>>2)<<6 | (R>>2)``, 255 = fruit."""
        if self._lut is None:
            self._lut = np.where(self.score_lut() >= self.threshold, 255, 0).astype(np.uint8)
        return self._lut

    def score_lut(self) -> np.ndarray:
        """(64³,) float32 table of the projections ``wᵀx`` (same index as :meth:`lut`)."""
        if self._score_lut is None:
            levels = 1 << LUT_BITS
            step = 256 // levels
            centre = np.arange(levels) * step + (step - 1) / 2.0
            b, g, r = np.meshgrid(centre, centre, centre, indexing="ij")
            grid = np.column_stack([b.ravel(), g.ravel(), r.ravel()])
            self._score_lut = self.project(grid).astype(np.float32)
        return self._score_lut

    def fruit_z(self, y: np.ndarray) -> np.ndarray:
        """Projections as standard scores of the training fruit class, ``(y − mean) / std``."""
        mean, std = self.projected.get("fruit_mean"), self.projected.get("fruit_std")
        if mean is None or not std:
            return np.full(np.shape(y), np.inf)  # a model without class statistics: no region test
        return (np.asarray(y, float) - mean) / std

    def to_dict(self) -> dict:
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "feature_space": self.feature_space,
            "w": self.w.tolist(),
            "threshold": float(self.threshold),
            "threshold_rule": "minimum Bayes error of the two projected training histograms",
            "prior_fruit": self.prior_fruit,
            "mean_fruit": self.mean_fruit.tolist(),
            "mean_background": self.mean_background.tolist(),
            "cov_fruit": self.cov_fruit.tolist(),
            "cov_background": self.cov_background.tolist(),
            "n_fruit": int(self.n_fruit),
            "n_background": int(self.n_background),
            "projected": self.projected,
            "training": self.training,
        } | ({} if self.region_max_green_red is None else {"region_max_green_red": float(self.region_max_green_red)}) \
          | ({} if self.verifier is None else {"verifier": self.verifier.to_dict()})

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "LDAModel":
        if d.get("format") != MODEL_FORMAT:
            raise DetectorModelError(f"{source}: key 'format' is {d.get('format')!r}, expected '{MODEL_FORMAT}'")
        try:
            fs = d["feature_space"]
            k = features(np.zeros((1, 3)), fs).shape[1]
            arr = {key: np.asarray(d[key], float) for key in
                   ("w", "mean_fruit", "mean_background", "cov_fruit", "cov_background")}
            threshold = float(d["threshold"])
        except KeyError as exc:
            raise DetectorModelError(f"{source}: key '{exc.args[0]}' is missing") from None
        except (TypeError, ValueError) as exc:
            raise DetectorModelError(f"{source}: bad value ({exc})") from None
        for key in ("w", "mean_fruit", "mean_background"):
            if arr[key].shape != (k,):
                raise DetectorModelError(
                    f"{source}: key '{key}' has shape {arr[key].shape}, expected ({k},) for '{fs}'")
        for key in ("cov_fruit", "cov_background"):
            if arr[key].shape != (k, k):
                raise DetectorModelError(f"{source}: key '{key}' has shape {arr[key].shape}, expected ({k}, {k})")
        if not all(np.all(np.isfinite(v)) for v in arr.values()) or not np.isfinite(threshold):
            raise DetectorModelError(f"{source}: contains NaN or infinity")
        gr = d.get("region_max_green_red")
        if gr is not None:
            try:
                gr = float(gr)
            except (TypeError, ValueError):
                raise DetectorModelError(f"{source}: key 'region_max_green_red' is {gr!r}, expected a number") from None
            if not (np.isfinite(gr) and gr > 0):
                raise DetectorModelError(f"{source}: key 'region_max_green_red' is {gr}, expected a positive number")
        verifier = None
        if d.get("verifier") is not None:
            from .verify import Verifier  # verify builds on this module

            verifier = Verifier.from_dict(d["verifier"], source)
        return cls(feature_space=fs, threshold=threshold, n_fruit=int(d.get("n_fruit", 0)),
                   n_background=int(d.get("n_background", 0)), prior_fruit=d.get("prior_fruit", 0.5),
                   projected=d.get("projected", {}), training=d.get("training", {}),
                   region_max_green_red=gr, verifier=verifier, **arr)


def describe_model(model: LDAModel) -> str:
    """One line on a trained model: training pixels, features, threshold, separation, errors."""
    p = model.projected
    line = (f"{model.n_fruit} fruit / {model.n_background} background pixels, features {model.feature_space}, "
            f"threshold {model.threshold:.4f}, fisher ratio {p.get('fisher_ratio', float('nan')):.2f}, "
            f"training miss rate {p.get('training_miss_rate', float('nan')):.3f}, "
            f"false-alarm rate {p.get('training_false_alarm_rate', float('nan')):.4f}")
    if model.region_max_green_red is not None:
        line += f", region G/R bound {model.region_max_green_red:.3f}"
    if model.verifier is not None:
        cv = model.verifier.training.get("cross_validated", {})
        line += (f", verifier on {len(model.verifier.features)} features, threshold {model.verifier.threshold:.3f}"
                 f" (held-out precision {cv.get('precision', float('nan')):.3f}, recall {cv.get('recall', float('nan')):.3f})")
    return line


def save_model(model: LDAModel, path: str | Path) -> Path:
    """Write a model as indented JSON; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(model.to_dict(), indent=1) + "\n")
    return path


_MODEL_CACHE: dict[str, LDAModel] = {}


def load_model(path: str | Path | None = None) -> LDAModel:
    """Read a model file; ``None`` gives the shipped default (``configs/detector-default.json``).

    A bare name such as ``"sim"`` or ``"default"`` means ``configs/detector-<name>.json``.
    """
    if path is None:
        path = DEFAULT_MODEL_PATH
    elif isinstance(path, str) and "/" not in path and not path.endswith(".json"):
        path = CONFIG_DIR / f"detector-{path}.json"
    path = Path(path)
    key = str(path.resolve())
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    if not path.is_file():
        raise DetectorModelError(f"{path}: detector model file not found")
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DetectorModelError(f"{path}: not a readable JSON model ({exc})") from None
    model = LDAModel.from_dict(d, source=str(path))
    _MODEL_CACHE[key] = model
    return model


def model_for_session(session_root: str | Path, requested: str | Path | None = None) -> LDAModel:
    """The detector model to use for a session.

    ``requested`` (a path or a bare name) wins.  Otherwise a simulated session (one with the
    simulator's ``simulation.yaml``) gets ``configs/detector-sim.json``, trained on the
    simulator's renders, and any other session the shipped default trained on real photos.
    """
    if requested is not None:
        return load_model(requested)
    if (Path(session_root) / "simulation.yaml").is_file():
        return load_model("sim")
    return load_model(None)


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------

def bayes_threshold(y_fruit: np.ndarray, y_background: np.ndarray, prior_fruit: float | None = 0.5,
                    bins: int = 512) -> tuple[float, float]:
    """Threshold minimising the Bayes error of two projected class histograms.

    Parameters
    ----------
    y_fruit, y_background : 1-D projections of each class.
    prior_fruit : P(fruit); ``None`` uses ``len(y_fruit) / (len(y_fruit) + len(y_background))``.
    bins : histogram bins over the joint range.

    Returns
    -------
    (threshold, error) — fruit is ``y ≥ threshold``; error is the minimised Bayes error.
    """
    y_fruit = np.asarray(y_fruit, float).ravel()
    y_background = np.asarray(y_background, float).ravel()
    if prior_fruit is None:
        prior_fruit = len(y_fruit) / (len(y_fruit) + len(y_background))
    lo = min(y_fruit.min(), y_background.min())
    hi = max(y_fruit.max(), y_background.max())
    edges = np.linspace(lo, hi + 1e-12, bins + 1)
    hf = np.histogram(y_fruit, edges)[0] / len(y_fruit)
    hb = np.histogram(y_background, edges)[0] / len(y_background)
    # threshold at edge i: fruit below edge i are missed, background at/above are false alarms
    missed = np.concatenate([[0.0], np.cumsum(hf)])
    false_alarm = 1.0 - np.concatenate([[0.0], np.cumsum(hb)])
    err = prior_fruit * missed + (1 - prior_fruit) * false_alarm
    best = np.flatnonzero(err == err.min())
    i = best[len(best) // 2]  # middle of a flat optimum
    return float(edges[i]), float(err[i])


def train_lda(fruit_bgr: np.ndarray, background_bgr: np.ndarray, feature_space: str = "rgb",
              prior_fruit: float | None = 0.5, training: dict | None = None) -> LDAModel:
    """Fit a Fisher discriminant from pixel samples.

    Parameters
    ----------
    fruit_bgr, background_bgr : (N, 3) BGR pixel colours, 0–255, of each class.
    feature_space : key of :data:`FEATURE_SPACES`.
    prior_fruit : fruit prior for the threshold (see :func:`bayes_threshold`).
    training : provenance stored in the model file.
    """
    xf = features(fruit_bgr, feature_space)
    xb = features(background_bgr, feature_space)
    if len(xf) < 2 or len(xb) < 2:
        raise DetectorModelError(
            f"training needs at least 2 pixels per class, got {len(xf)} fruit and {len(xb)} background")
    mf, mb = xf.mean(0), xb.mean(0)
    cf = np.atleast_2d(np.cov(xf, rowvar=False))
    cb = np.atleast_2d(np.cov(xb, rowvar=False))
    # within-class scatter as the sum of the class covariances (scale does not change w's direction)
    sw = cf + cb
    sw += np.eye(len(sw)) * 1e-9 * max(np.trace(sw), 1e-12)
    w = np.linalg.solve(sw, mf - mb)
    w /= np.linalg.norm(w)
    yf, yb = xf @ w, xb @ w
    t, err = bayes_threshold(yf, yb, prior_fruit)
    projected = {
        "fruit_mean": float(yf.mean()), "fruit_std": float(yf.std()),
        "background_mean": float(yb.mean()), "background_std": float(yb.std()),
        "fisher_ratio": float((yf.mean() - yb.mean()) ** 2 / (yf.var() + yb.var() + 1e-300)),
        "training_miss_rate": float(np.mean(yf < t)),
        "training_false_alarm_rate": float(np.mean(yb >= t)),
        "bayes_error": err,
    }
    return LDAModel(feature_space=feature_space, w=w, threshold=t, mean_fruit=mf, mean_background=mb,
                    cov_fruit=cf, cov_background=cb, n_fruit=len(xf), n_background=len(xb),
                    prior_fruit=prior_fruit, projected=projected, training=dict(training or {}))


def pixels_from_mask(image_bgr: np.ndarray, mask: np.ndarray, ignore: np.ndarray | None = None,
                     max_per_class: int | None = 200_000, rng=None) -> tuple[np.ndarray, np.ndarray]:
    """Split an image's pixels into fruit (mask ≠ 0) and background samples.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8.
    mask : (H, W) non-zero = fruit.
    ignore : optional (H, W) non-zero = use for neither class.
    max_per_class : random subsample cap per class (None = all).

    Returns
    -------
    (fruit (N,3), background (M,3)) BGR uint8.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    pix = image_bgr.reshape(-1, 3)
    fg = np.asarray(mask).reshape(-1) != 0
    use = np.ones_like(fg) if ignore is None else np.asarray(ignore).reshape(-1) == 0
    out = []
    for sel in (fg & use, ~fg & use):
        idx = np.flatnonzero(sel)
        if max_per_class is not None and len(idx) > max_per_class:
            idx = rng.choice(idx, max_per_class, replace=False)
        out.append(pix[idx])
    return out[0], out[1]


def masks_from_boxes(shape: tuple[int, int], boxes: np.ndarray, shrink: float = 0.8,
                     margin: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Fruit and ignore masks from box annotations.

    The fruit mask is the ellipse inscribed in each box, its semi-axes scaled by ``shrink``
    (hand-drawn boxes are loose). Background is everything outside every box grown by
    ``margin`` × its size; the ring in between is returned as ``ignore``.

    Parameters
    ----------
    shape : (H, W).
    boxes : (N, 4) x0, y0, x1, y1 pixels.

    Returns
    -------
    (fruit, ignore) uint8 masks, 255 = set.
    """
    h, w = shape[:2]
    fruit = np.zeros((h, w), np.uint8)
    near = np.zeros((h, w), np.uint8)
    for x0, y0, x1, y1 in np.asarray(boxes, float).reshape(-1, 4):
        cx, cy, ax, ay = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
        cv2.ellipse(fruit, (int(round(cx)), int(round(cy))),
                    (max(1, int(round(ax * shrink))), max(1, int(round(ay * shrink)))), 0, 0, 360, 255, -1)
        mx, my = ax * 2 * margin, ay * 2 * margin
        cv2.rectangle(near, (int(x0 - mx), int(y0 - my)), (int(np.ceil(x1 + mx)), int(np.ceil(y1 + my))), 255, -1)
    ignore = np.where((near > 0) & (fruit == 0), 255, 0).astype(np.uint8)
    return fruit, ignore


_BOX_KEYS = ("x0", "y0", "x1", "y1")


def read_boxes(path: str | Path, scale: float = 1.0, image_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a ``[{label, x0, y0, x1, y1}, …]`` JSON box file into (N, 4), scaled by ``scale``.

    Every box must have finite numbers with x0 < x1 and y0 < y1; with ``image_shape`` (H, W)
    of the image the file annotates, it must also overlap that image (a box partly outside is
    kept: :func:`masks_from_boxes` clips it). A bad box is a CitrusmapError naming the file,
    the box's index and the value.
    """
    path = Path(path)
    try:
        items = json.loads(path.read_text())
    except FileNotFoundError:
        raise CitrusmapError(f"{path}: box file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CitrusmapError(f"{path}: not a list of {{x0,y0,x1,y1}} boxes ({exc})") from None
    if not isinstance(items, list):
        kind = {dict: "an object", str: "a string", bool: "a boolean", type(None): "null"}.get(type(items), "a number")
        raise CitrusmapError(f"{path}: not a list of {{x0,y0,x1,y1}} boxes (the file holds {kind})")
    boxes = np.array([_read_box(b, f"{path}: box [{i}]") for i, b in enumerate(items)], float).reshape(-1, 4)
    if image_shape is not None:
        _check_boxes_overlap(boxes, image_shape, path)
    return boxes * scale


def _read_box(item, where: str) -> list[float]:
    """One box's [x0, y0, x1, y1]; ``where`` (file and index) prefixes the error."""
    if not isinstance(item, dict):
        raise CitrusmapError(f"{where}: not a {{x0,y0,x1,y1}} object: {item!r}")
    coords = []
    for key in _BOX_KEYS:
        if key not in item:
            raise CitrusmapError(f"{where}: key '{key}' is missing")
        coords.append(_box_coordinate(item[key], f"{where}: '{key}'"))
    for lo, hi in ((0, 2), (1, 3)):
        # an inverted or empty box is an annotation error; it would mark no fruit pixel
        if not coords[lo] < coords[hi]:
            raise CitrusmapError(f"{where}: inverted or empty box: {_BOX_KEYS[lo]} {coords[lo]:g} is not less "
                                 f"than {_BOX_KEYS[hi]} {coords[hi]:g}")
    return coords


def _box_coordinate(value, where: str) -> float:
    """A coordinate as float; numeric strings pass as they always did."""
    try:
        # JSON true/false would pass float() as 1/0
        number = float("nan") if isinstance(value, bool) else float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not np.isfinite(number):  # Python's json reads NaN and Infinity
        raise CitrusmapError(f"{where} is {value!r}, not a finite number of pixels")
    return number


def _check_boxes_overlap(boxes: np.ndarray, image_shape: tuple[int, int], path: Path) -> None:
    """A box wholly outside its image marks no pixel: the annotation is for another image or size."""
    h, w = image_shape[:2]
    for i, (x0, y0, x1, y1) in enumerate(boxes):
        if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
            raise CitrusmapError(f"{path}: box [{i}] ({x0:g}, {y0:g})–({x1:g}, {y1:g}) lies wholly outside "
                                 f"the {w}×{h} image")


# --------------------------------------------------------------------------------------------
# applying
# --------------------------------------------------------------------------------------------

def segment(image_bgr: np.ndarray, model: LDAModel | None = None) -> np.ndarray:
    """Fruit mask of an image.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR (a (H, W) grey image is treated as B = G = R).
    model : the discriminant; None = the shipped default.

    Returns
    -------
    (H, W) uint8 mask, 255 = fruit, 0 = background.
    """
    model = load_model() if model is None else model
    img = np.asarray(image_bgr)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.size == 0:
        return np.zeros(img.shape[:2], np.uint8)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    # cv2.split of a crop (a strided view, as pipeline.track's windows are) costs more than
    # copying it first; a whole image is already contiguous and not copied
    img = np.ascontiguousarray(img[:, :, :3])
    b, g, r = cv2.split(img)
    # per-channel tables give each channel's share of the LUT index; OR-ing them is the index
    t_b, t_g, t_r = _INDEX_TABLES
    idx = cv2.bitwise_or(cv2.bitwise_or(cv2.LUT(b, t_b), cv2.LUT(g, t_g)), cv2.LUT(r, t_r))
    return np.take(model.lut(), idx)


def median_green_red(bgr_pixels: np.ndarray) -> float:
    """Median G / (R + 1) of (N, 3) BGR pixels (8-bit values): how yellow a region is."""
    px = np.asarray(bgr_pixels).reshape(-1, 3)
    return channels_green_red(px[:, 1], px[:, 2])


def channels_green_red(green: np.ndarray, red: np.ndarray) -> float:
    """:func:`median_green_red` of pixels given as their G and R values (N,) apart (picking two
    channels of an image region costs less than gathering (N, 3) pixels)."""
    if not len(green):
        return float("nan")
    return float(finite_median(np.asarray(green, float) / (np.asarray(red, float) + 1.0)))


def finite_median(values: np.ndarray):
    """``np.median`` of a non-empty 1-D array without NaN, bitwise the same value, cheaper.

    np.median also partitions the largest element into place to look for NaN; without NaN
    the partition about the middle element(s) and the same mean of them is all it needs.
    """
    x = np.asarray(values)
    k = len(x) // 2
    if len(x) % 2:
        return np.partition(x, k)[k:k + 1].mean()
    return np.partition(x, (k - 1, k))[k - 1:k + 1].mean()


def region_green_red_bound(images_bgr, fruit_ids, min_pixels: int = 200, margin: float = 0.03) -> float:
    """``region_max_green_red`` from training images and per-pixel fruit ids (−1 = not fruit):
    the largest median G/R over the fruit regions of at least ``min_pixels``, plus ``margin``."""
    worst = 0.0
    for img, ids in zip(images_bgr, fruit_ids):
        ids = np.asarray(ids)
        for f in np.unique(ids[ids >= 0]):
            sel = ids == f
            if np.count_nonzero(sel) >= min_pixels:
                worst = max(worst, median_green_red(np.asarray(img)[sel]))
    if worst == 0.0:
        raise CitrusmapError(f"no fruit region of at least {min_pixels} pixels to set the region colour bound")
    return worst + margin


def pixel_scores(bgr_pixels: np.ndarray, model: LDAModel) -> np.ndarray:
    """(N,) projections ``wᵀx`` of (N, 3) uint8 BGR pixels through the model's table."""
    px = np.asarray(bgr_pixels, np.uint8).reshape(-1, 3)
    return channel_scores(px[:, 0], px[:, 1], px[:, 2], model)


def channel_scores(blue: np.ndarray, green: np.ndarray, red: np.ndarray, model: LDAModel) -> np.ndarray:
    """:func:`pixel_scores` of uint8 pixels given as their B, G and R values (N,) apart."""
    t_b, t_g, t_r = _INDEX_TABLES
    return np.take(model.score_lut(), t_b[blue] | t_g[green] | t_r[red])


_levels = np.arange(256, dtype=np.int32) >> (8 - LUT_BITS)
_INDEX_TABLES = (_levels << (2 * LUT_BITS), _levels << LUT_BITS, _levels.copy())


def training_pixels(images_bgr, boxes=None, masks=None, scale: float = 1.0, shrink: float = 0.8,
                    margin: float = 0.15, max_per_class: int = 200_000, seed: int = 0):
    """Pool fruit/background pixel samples from annotated images.

    Parameters
    ----------
    images_bgr : sequence of (H, W, 3) uint8 images.
    boxes : per image (N, 4) boxes in that image's pixels (see :func:`masks_from_boxes`), or
    masks : per image (H, W) masks, non-zero = fruit.
    scale : resize images (and boxes/masks) by this factor first, as the detector will.
    max_per_class : per-image cap on samples of each class.

    Returns
    -------
    (fruit (N, 3), background (M, 3)) BGR uint8 samples.
    """
    if (boxes is None) == (masks is None):
        raise CitrusmapError("training needs either boxes or masks for every image")
    if not (isinstance(scale, (int, float, np.number)) and np.isfinite(scale) and scale > 0):
        raise CitrusmapError(f"training scale {scale!r}: must be a positive number")
    rng = np.random.default_rng(seed)
    fruit, background = [], []
    for i, img in enumerate(images_bgr):
        if scale != 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        if boxes is not None:
            fg, ignore = masks_from_boxes(img.shape[:2], np.asarray(boxes[i], float) * scale, shrink, margin)
        else:
            fg = np.asarray(masks[i])
            if scale != 1.0:
                fg = cv2.resize(fg.astype(np.uint8), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
            ignore = None
        f, b = pixels_from_mask(img, fg, ignore, max_per_class, rng)
        fruit.append(f)
        background.append(b)
    return np.concatenate(fruit), np.concatenate(background)
