"""One contract for every detector, the way PyOD and scikit-learn users expect it:

    det.fit(X, y=None, *, X_val=None, X_cal=None, groups=None) -> det
                                               trained on normal rows only (`groups`: each row's recording,
                                               where a detector holds rows out); X_val: normal validation rows
                                               for early stopping; the alarm threshold (`threshold_`) is learnt
                                               from the normal calibration rows X_cal (X_val where none is given)
    det.decision_function(X) -> (n,) scores    higher = more anomalous
    det.stream_scores(X, streams, end_s)       the scores of clips of whole recordings (each row's recording and
                                               clip end): a detector with evidence over time (FusedDetector's
                                               `window_s`) uses the stream; every other, decision_function
    det.predict(X) -> (n,) 0/1                 1 where the score exceeds `threshold_`
    det.save(folder); Detector.load(folder)   detector.json + weights.safetensors (+ pipeline.skops for the
                                               scikit-learn references): no pickle, loading runs no code

The threshold's method and parameters are constructor arguments (`threshold`, `percentile`, `k`); the
calibration scores behind it stay on the object (`val_scores_`), saved and loaded with it. The pipeline passes
X_val and X_cal from disjoint recordings (`pipeline.data.validation_parts`), so the threshold is never fitted on
the scores that picked the epoch. Learned
statistics end in `_`. FeatureAEDetector is MADRI's model, PixelAEDetector the full-video baseline,
FusedDetector one autoencoder per modality fused by calibrated p-values, ReferenceDetector the scikit-learn
references (a Pipeline: `Standardize` then the estimator),
RuleScorer the trivial references (clip time, gripper and torque rules by task phase)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import json

import numpy as np
import torch
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.pipeline import Pipeline
from torch import nn
from tqdm.auto import tqdm

from . import paths
from .ingest.graphs import relation_mass
from .modalities import COMBINERS, EFFORT, MOTION, SCENE_MASS, SEQUENCE, SHARED_UNIT, UNSCORED, VIEWS
from .models.autoencoder import FeatureAutoencoder
from .models.pixel_autoencoder import PixelAutoencoder
from .scoring import fit_threshold

# The pixel autoencoder's 3-D convolutions run in channels-last layout (its weights; oneDNN then keeps every
# activation in it): the same arithmetic, with a training epoch up to 1.4x (16x64x64 clips; within the run-to-run
# spread there) and ~1.5x (the paper's 32x224x224) faster on an AVX2 CPU (bench/bench_train.py).
CHANNELS_LAST = torch.channels_last_3d


DETECTOR_CLASSES: dict[str, type] = {}  # class name -> Detector subclass, filled as each subclass is defined


class Detector:
    """The shared half of the contract: thresholds, predict, save/load. A subclass implements
    `_fit(X, X_val, groups)`, `decision_function(X)` and its state (`to_state` / `from_state`); defining the
    subclass makes its saved folders loadable (`DETECTOR_CLASSES`)."""

    name = "detector"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        DETECTOR_CLASSES[cls.__name__] = cls

    def __init__(self, threshold: str = "percentile", percentile: float = 95.0, k: float = 3.0):
        self.threshold, self.percentile, self.k = threshold, percentile, k
        self.history_: dict = {"train_loss": [], "val_loss": []}

    def fit(self, X, y=None, *, X_val=None, X_cal=None, groups=None, cal_streams=None) -> "Detector":
        """Train on the normal rows X (y is ignored: the detectors are unsupervised; `groups`: the recording of
        each row, for detectors that hold rows of their own out); X_val: normal validation rows for early
        stopping; learn `threshold_` from the scores of the normal calibration rows X_cal (without X_cal: of
        X_val, at least 2 rows; `cal_streams`: their recordings and clip ends, to score them as
        `stream_scores` scores recordings)."""
        self._fit(X, X_val, groups)
        self.threshold_ = None
        self.val_scores_ = None
        cal = X_cal if X_cal is not None else X_val
        if cal is not None and len(cal):
            self.val_scores_ = (self.decision_function(cal) if cal_streams is None
                                else self.stream_scores(cal, *cal_streams))
            self.threshold_ = fit_threshold(self.val_scores_, self.threshold, self.percentile, self.k)
        return self

    def _fit(self, X, X_val, groups=None) -> None:
        raise NotImplementedError

    def decision_function(self, X) -> np.ndarray:
        raise NotImplementedError

    def stream_scores(self, X, streams, end_s) -> np.ndarray:
        """The scores of clips of whole recordings (`streams`: each row's recording, `end_s`: its clip's end, in
        any order); a detector that scores each clip on its own returns `decision_function(X)`."""
        return self.decision_function(X)

    def predict(self, X) -> np.ndarray:
        """0 (normal) / 1 (anomaly): the score against the threshold learnt at fit time."""
        if getattr(self, "threshold_", None) is None:
            raise ValueError(f"{self.name}: no threshold learnt; fit with X_val (normal validation rows) first")
        return (self.decision_function(X) > self.threshold_).astype(int)

    def describe(self) -> dict:
        """The settings worth logging beside the run (MLflow params)."""
        return {"threshold": self.threshold, "threshold_percentile": self.percentile, "threshold_k": self.k}

    def block_errors(self, X) -> dict[str, np.ndarray]:
        """The error per modality block (which modality raised the alarm); detectors without blocks: none."""
        return {}

    # ---- persistence: JSON + safetensors (+ skops for scikit-learn), never pickle
    def to_state(self) -> tuple[dict, dict, object]:
        """(JSON-able settings, {name: array} of learned arrays, a scikit-learn object or None): the one
        description of a fitted detector, written by `save` and by a live bundle (`live/bundle.py`)."""
        raise NotImplementedError

    @classmethod
    def from_state(cls, meta: dict, arrays: dict, sk) -> "Detector":
        """The detector `to_state` described (its threshold is set by the caller)."""
        raise NotImplementedError

    def save(self, path: Path) -> Path:
        """Into the folder `path`: detector.json, weights.safetensors, and pipeline.skops where a scikit-learn
        estimator is part of it (written whole or not at all)."""
        from safetensors.numpy import save_file
        path = Path(path)
        state, arrays, sk = self.to_state()
        if getattr(self, "val_scores_", None) is not None:
            arrays["val_scores"] = np.asarray(self.val_scores_, np.float64)
        meta = {"format": DETECTOR_FORMAT, "class": type(self).__name__, "threshold": self.threshold,
                "percentile": self.percentile, "k": self.k, "threshold_": getattr(self, "threshold_", None),
                "history_": self.history_, "state": state}
        with paths.atomic_write(path) as tmp:
            tmp.mkdir(parents=True)
            save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp / "weights.safetensors"))
            if sk is not None:
                import skops.io as sio
                sio.dump(sk, tmp / "pipeline.skops")
            (tmp / "detector.json").write_text(json.dumps(meta, default=float))
        return path

    @staticmethod
    def load(path: Path) -> "Detector":
        """A detector folder written by `save`. Nothing in it can run code: JSON, safetensors, and a skops
        file whose types must all be in SKOPS_TRUSTED."""
        from safetensors import SafetensorError
        from safetensors.numpy import load_file
        path = Path(path)
        try:
            meta = json.loads((path / "detector.json").read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: not a MADRI detector folder (detector.json: {e})") from e
        if meta.get("class") not in DETECTOR_CLASSES:  # a registered model's class defined in a module of its own
            from .modalities import import_detectors
            import_detectors()
        if meta.get("format") != DETECTOR_FORMAT or meta.get("class") not in DETECTOR_CLASSES:
            raise ValueError(f"{path / 'detector.json'}: format {meta.get('format')!r} / class {meta.get('class')!r} "
                             f"is not a MADRI detector ({DETECTOR_FORMAT}: {', '.join(DETECTOR_CLASSES)})")
        try:
            arrays = load_file(str(path / "weights.safetensors"))
        except (SafetensorError, OSError) as e:
            raise ValueError(f"{path / 'weights.safetensors'}: not a readable safetensors file ({e})") from e
        sk = None
        if (path / "pipeline.skops").exists():
            import skops.io as sio
            f = path / "pipeline.skops"
            try:
                untrusted = sorted(set(sio.get_untrusted_types(file=f)) - set(SKOPS_TRUSTED))
            except Exception as e:  # not a zip / not a skops file
                raise ValueError(f"{f}: not a readable skops file ({type(e).__name__}: {e})") from e
            if untrusted:
                raise ValueError(f"{f}: refused: holds types outside the trusted list ({', '.join(untrusted)})")
            sk = sio.load(f, trusted=list(SKOPS_TRUSTED))
        det = DETECTOR_CLASSES[meta["class"]].from_state(meta["state"], arrays, sk)
        det.threshold, det.percentile, det.k = meta["threshold"], meta["percentile"], meta["k"]
        det.threshold_, det.history_ = meta["threshold_"], meta["history_"]
        det.val_scores_ = arrays.get("val_scores")
        return det


def _net_arrays(net: nn.Module) -> dict:
    return {f"net.{k}": v.detach().cpu().numpy() for k, v in net.state_dict().items()}


def _load_net(net: nn.Module, arrays: dict) -> nn.Module:
    net.load_state_dict({k[4:]: torch.from_numpy(v) for k, v in arrays.items() if k.startswith("net.")})
    return net.eval()


def _finite(X: np.ndarray, what: str = "X") -> np.ndarray:
    X = np.asarray(X, dtype=np.float32)
    if X.ndim != 2:
        raise ValueError(f"{what} must be 2-D (rows x features), got shape {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError(f"{what} holds NaN or inf in {int((~np.isfinite(X)).any(1).sum())} rows: leave out "
                         "clips with incomplete modalities before fitting or scoring")
    return X


class Standardize(TransformerMixin, BaseEstimator):
    """Zero mean, unit variance per column, fitted on the training rows; constant columns stay unscaled.
    float32 throughout, like the features (scikit-learn's StandardScaler accumulates in float64 and
    would change every score in its last digits)."""

    def fit(self, X, y=None):
        X = _finite(X, "training features")
        self.mean_ = X.mean(0)
        sd = X.std(0)
        self.scale_ = np.where(sd > 1e-6, sd, 1.0).astype(np.float32)
        return self

    def transform(self, X):
        return (_finite(X) - self.mean_) / self.scale_


@dataclass
class TrainConfig:
    epochs: int = 30
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.1
    patience: int = 10
    seed: int = 0


def fit_epochs(net: nn.Module, X: torch.Tensor, V: torch.Tensor | None, cfg: TrainConfig, desc: str,
               progress: bool = True) -> dict:
    """L1 reconstruction with AdamW; keeps the weights of the best validation epoch (early stopping).
    X, V: float tensors (or uint8 pixels, scaled to [0, 1] per batch)."""
    g = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    loss_fn = nn.L1Loss()
    hist = {"train_loss": [], "val_loss": []}
    best, best_state, bad = float("inf"), None, 0
    bar = tqdm(range(cfg.epochs), desc=desc, unit="epoch", disable=not progress)
    for _ in bar:
        net.train()
        order = torch.randperm(len(X), generator=g)
        total = 0.0
        for i in range(0, len(X), cfg.batch_size):
            idx = order[i:i + cfg.batch_size]
            if len(idx) < 2 and len(X) >= 2:  # BatchNorm needs two rows
                continue
            xb = _as_float(X[idx])
            loss = loss_fn(net(xb), xb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        hist["train_loss"].append(total / len(X))
        val = _recon_error(net, V, cfg.batch_size).mean().item() if V is not None and len(V) else hist["train_loss"][-1]
        hist["val_loss"].append(val)
        bar.set_postfix(train=f"{hist['train_loss'][-1]:.4f}", val=f"{val:.4f}")
        if val < best - 1e-6:
            best, bad = val, 0
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        else:
            bad += 1
            if bad >= cfg.patience:
                break
    if best_state is not None:
        net.load_state_dict(best_state)
    hist["best_epoch"] = int(np.argmin(hist["val_loss"])) + 1
    return hist


def _as_float(x: torch.Tensor) -> torch.Tensor:
    return x.float().div_(255.0) if x.dtype == torch.uint8 else x


@torch.inference_mode()
def _recon_error(net: nn.Module, X: torch.Tensor, batch: int, reduce_dims=None) -> torch.Tensor:
    """Absolute reconstruction error per row (mean over every non-batch dimension, or per element)."""
    net.eval()
    out = []
    for i in range(0, len(X), batch):
        xb = _as_float(X[i:i + batch])
        e = (net(xb) - xb).abs()
        out.append(e.flatten(1).mean(1) if reduce_dims is None else e)
    return torch.cat(out) if out else torch.zeros(0)


class FeatureAEDetector(Detector):
    """MLP autoencoder on standardised features (fitted on the training rows only).
    Score: mean absolute reconstruction error. `blocks` (name -> width, in column order) lets
    `block_errors` split the error by modality."""

    name = "feature_ae"

    def __init__(self, bottleneck=16, enc_layers=3, dec_layers=2, dropout=0.1, lr=1e-4, weight_decay=0.1,
                 epochs=30, batch_size=32, patience=10, seed=0, blocks: dict | None = None, progress=True,
                 threshold="percentile", percentile=95.0, k=3.0):
        super().__init__(threshold, percentile, k)
        self.config = dict(bottleneck=bottleneck, enc_layers=enc_layers, dec_layers=dec_layers, dropout=dropout)
        self.train_cfg = TrainConfig(epochs, batch_size, lr, weight_decay, patience, seed)
        self.blocks = dict(blocks or {})
        self.progress = progress

    def describe(self) -> dict:
        return {**self.config, **super().describe()}

    def _std(self, X):
        return torch.from_numpy(self.scaler_.transform(X))

    def _fit(self, X, X_val, groups=None):
        X = _finite(X, "training features")
        if len(X) < 2:
            raise ValueError(f"need at least 2 normal training rows, got {len(X)}")
        if self.blocks and sum(self.blocks.values()) != X.shape[1]:
            raise ValueError(f"blocks {self.blocks} add up to {sum(self.blocks.values())}, X has {X.shape[1]} columns")
        torch.manual_seed(self.train_cfg.seed)
        self.scaler_ = Standardize().fit(X)
        self.net_ = FeatureAutoencoder(X.shape[1], **self.config)
        V = self._std(X_val) if X_val is not None and len(X_val) else None
        self.history_ = fit_epochs(self.net_, self._std(X), V, self.train_cfg, "autoencoder", self.progress)

    def decision_function(self, X):
        return _recon_error(self.net_, self._std(X), 256).numpy().astype(np.float64)

    def to_state(self):
        from dataclasses import asdict
        return ({"config": self.config, "train": asdict(self.train_cfg), "blocks": self.blocks,
                 "input_dim": int(self.scaler_.mean_.shape[0])},
                {**_net_arrays(self.net_), "scaler.mean": self.scaler_.mean_, "scaler.scale": self.scaler_.scale_}, None)

    @classmethod
    def from_state(cls, st, arrays, sk):
        tr = st["train"]
        det = cls(**st["config"], lr=tr["lr"], weight_decay=tr["weight_decay"], epochs=tr["epochs"],
                  batch_size=tr["batch_size"], patience=tr["patience"], seed=tr["seed"], blocks=st["blocks"],
                  progress=False)
        det.scaler_ = Standardize()
        det.scaler_.mean_, det.scaler_.scale_ = arrays["scaler.mean"], arrays["scaler.scale"]
        det.net_ = _load_net(FeatureAutoencoder(st["input_dim"], **st["config"]), arrays)
        return det

    def block_errors(self, X) -> dict[str, np.ndarray]:
        E = _recon_error(self.net_, self._std(X), 256, reduce_dims=False).numpy()
        out, i = {}, 0
        for name, w in (self.blocks or {"all": E.shape[1]}).items():
            out[name] = E[:, i:i + w].mean(1)
            i += w
        return out


def _reference_estimator(kind: str, n_rows: int, seed: int):
    from sklearn.decomposition import PCA
    from sklearn.ensemble import IsolationForest
    from sklearn.svm import OneClassSVM
    if kind == "iforest":
        return IsolationForest(n_estimators=200, random_state=seed)
    if kind == "ocsvm":
        return OneClassSVM(gamma="scale", nu=0.1)
    # components explaining 90 % of the variance
    return PCA(n_components=min(0.9, n_rows - 1) if n_rows > 2 else 1, svd_solver="full", random_state=seed)


class ReferenceDetector(Detector):
    """Reference detectors on standardised features, each a scikit-learn Pipeline (Standardize, then the
    estimator): iforest (Isolation Forest), ocsvm (One-Class SVM), pca (PCA reconstruction error, the
    components explaining 90 % of the variance). PyOD wraps the same two scikit-learn estimators with a
    shifted score; its PCA scores distances to the principal hyperplanes, not the reconstruction error."""

    KINDS = ("iforest", "ocsvm", "pca")

    def __init__(self, kind: str = "iforest", seed: int = 0, threshold="percentile", percentile=95.0, k=3.0):
        if kind not in self.KINDS:
            raise ValueError(f"unknown reference detector {kind!r}; choose one of {self.KINDS}")
        super().__init__(threshold, percentile, k)
        self.kind, self.seed, self.name = kind, seed, kind

    def _fit(self, X, X_val, groups=None):
        X = _finite(X, "training features")
        self.pipeline_ = Pipeline([("scale", Standardize()),
                                   ("model", _reference_estimator(self.kind, len(X), self.seed))]).fit(X)

    def decision_function(self, X):
        X = _finite(X)
        if self.kind == "pca":
            Z = self.pipeline_[:-1].transform(X)
            pca = self.pipeline_[-1]
            return np.abs(Z - pca.inverse_transform(pca.transform(Z))).mean(1)
        return -self.pipeline_.score_samples(X)

    def to_state(self):
        return {"kind": self.kind, "seed": self.seed}, {}, self.pipeline_

    @classmethod
    def from_state(cls, st, arrays, sk):
        det = cls(st["kind"], st["seed"])
        det.pipeline_ = sk
        return det


class RuleScorer(Detector):
    """The trivial references a learned model must beat, fitted on normal training clips only:

    - clip_time: X = [time since the recording started]; the score is that time;
    - gripper_rule: X = [phase, finger opening per bin]; the largest distance (m) of the opening from
      the normal training mean of that phase and bin;
    - torque_rule: X = [phase, joint torque per bin and joint]; the largest deviation from the normal
      training mean of that phase, bin and joint, in units of its normal standard deviation.

    A phase the training clips never showed falls back to the statistics over every phase."""

    KINDS = ("clip_time", "gripper_rule", "torque_rule")

    def __init__(self, kind: str = "torque_rule", threshold="percentile", percentile=95.0, k=3.0):
        if kind not in self.KINDS:
            raise ValueError(f"unknown rule {kind!r}; choose one of {self.KINDS}")
        super().__init__(threshold, percentile, k)
        self.kind, self.name = kind, kind

    def _fit(self, X, X_val, groups=None):
        X = _finite(X, "training inputs")
        if self.kind == "clip_time":
            return
        if X.shape[1] < 2:
            raise ValueError(f"{self.kind}: X must hold the phase and at least one value column, got {X.shape[1]} columns")
        phase, V = X[:, 0].astype(int), X[:, 1:].astype(np.float64)
        self.global_ = (V.mean(0), V.std(0))
        self.stats_ = {int(ph): (V[phase == ph].mean(0), V[phase == ph].std(0)) for ph in np.unique(phase)}
        # a column (nearly) constant within a phase: a tenth of its typical within-phase spread sets its unit
        self.floor_ = 0.1 * np.median(np.stack([sd for _, sd in self.stats_.values()]), axis=0) + 1e-9

    def decision_function(self, X):
        X = _finite(X)
        if self.kind == "clip_time":
            return X[:, 0].astype(np.float64)
        phase, V = X[:, 0].astype(int), X[:, 1:].astype(np.float64)
        mu = np.stack([self.stats_.get(int(ph), self.global_)[0] for ph in phase])
        if self.kind == "gripper_rule":
            return np.abs(V - mu).max(1)
        sd = np.stack([self.stats_.get(int(ph), self.global_)[1] for ph in phase])
        return (np.abs(V - mu) / np.maximum(sd, self.floor_)).max(1)

    def to_state(self):
        if self.kind == "clip_time":
            return {"kind": self.kind, "phases": []}, {}, None
        arrays = {"global.mean": self.global_[0], "global.sd": self.global_[1], "floor": self.floor_}
        for ph, (mu, sd) in self.stats_.items():
            arrays[f"phase{ph}.mean"], arrays[f"phase{ph}.sd"] = mu, sd
        return {"kind": self.kind, "phases": sorted(self.stats_)}, arrays, None

    @classmethod
    def from_state(cls, st, arrays, sk):
        det = cls(st["kind"])
        if st["kind"] != "clip_time":
            det.global_ = (arrays["global.mean"], arrays["global.sd"])
            det.floor_ = arrays["floor"]
            det.stats_ = {int(ph): (arrays[f"phase{ph}.mean"], arrays[f"phase{ph}.sd"]) for ph in st["phases"]}
        return det


class PixelAEDetector(Detector):
    """The full-video baseline behind the same contract: X is (clips, 1, T, H, W) pixels (uint8, or float
    in [0, 1]); score = mean absolute pixel error."""

    name = "pixel_baseline"

    def __init__(self, channels=(16, 32, 64), lr=1e-3, epochs=30, batch_size=4, patience=10, seed=0,
                 weight_decay=0.0, progress=True, threshold="percentile", percentile=95.0, k=3.0):
        super().__init__(threshold, percentile, k)
        self.channels = tuple(channels)
        self.train_cfg = TrainConfig(epochs, batch_size, lr, weight_decay, patience, seed)
        self.progress = progress

    def describe(self) -> dict:
        return {"channels": str(self.channels), **super().describe()}

    @staticmethod
    def _net(in_channels: int, channels) -> PixelAutoencoder:
        """The autoencoder as it is fitted and loaded: in channels-last layout."""
        return PixelAutoencoder(in_channels, channels).to(memory_format=CHANNELS_LAST)

    @staticmethod
    def _tensor(X) -> torch.Tensor:
        X = torch.as_tensor(X)
        if X.ndim != 5:
            raise ValueError(f"pixel clips must be shaped (clips, channels, T, H, W), got {tuple(X.shape)}")
        return X

    def _fit(self, X, X_val, groups=None):
        X = self._tensor(X)
        torch.manual_seed(self.train_cfg.seed)
        self.net_ = self._net(X.shape[1], self.channels)
        self.net_.check(X.shape)
        self.input_shape_ = tuple(X.shape[1:])
        V = self._tensor(X_val) if X_val is not None and len(X_val) else None
        self.history_ = fit_epochs(self.net_, X, V, self.train_cfg, "pixel autoencoder", self.progress)

    def decision_function(self, X):
        X = self._tensor(X)
        if tuple(X.shape[1:]) != self.input_shape_:
            raise ValueError(f"clips shaped {tuple(X.shape[1:])}, the detector was trained on {self.input_shape_}")
        return _recon_error(self.net_, X, self.train_cfg.batch_size).numpy().astype(np.float64)

    def to_state(self):
        from dataclasses import asdict
        return {"channels": list(self.channels), "train": asdict(self.train_cfg),
                "input_shape_": list(self.input_shape_)}, _net_arrays(self.net_), None

    @classmethod
    def from_state(cls, st, arrays, sk):
        tr = st["train"]
        det = cls(channels=tuple(st["channels"]), lr=tr["lr"], epochs=tr["epochs"], batch_size=tr["batch_size"],
                  patience=tr["patience"], seed=tr["seed"], weight_decay=tr["weight_decay"], progress=False)
        det.input_shape_ = tuple(st["input_shape_"])
        det.net_ = _load_net(cls._net(det.input_shape_[0], det.channels), arrays)
        return det

    @torch.inference_mode()
    def reconstruct(self, X) -> np.ndarray:
        self.net_.eval()
        return self.net_(_as_float(self._tensor(X))).numpy()


def tail_pvalues(calibration: np.ndarray, scores: np.ndarray, tail: float = 0.1, min_scale: float = 0.0,
                 log: bool = False) -> np.ndarray:
    """Conformal p-values of `scores` against the normal `calibration` scores (higher = more anomalous):
    (1 + #{calibration >= s}) / (n + 1), interpolated between calibration scores so that ties do not pile up,
    and beyond the top `tail` share continued by an exponential tail fitted to it (peaks over a threshold with
    a shape of 0; its scale at least `min_scale`): a score past every calibration score gets a p-value below
    1/(n + 1) that keeps falling. `log`: the tail is fitted to the logarithm of the (non-negative) scores, a
    power law (Hill's estimator), for scores whose normal tail is heavy (a distance, a reconstruction error):
    a score ten times the normal tail's is strong evidence, not astronomical evidence."""
    cal = np.sort(np.asarray(calibration, np.float64))
    s = np.asarray(scores, np.float64)
    if log:
        floor = max(float(cal[cal > 0].min()) if (cal > 0).any() else 1e-12, 1e-12) / 2
        cal, s = np.log(np.maximum(cal, floor)), np.where(np.isnan(s), np.nan, np.log(np.maximum(s, floor)))
    n = len(cal)
    if n < 2:
        raise ValueError(f"need at least 2 calibration scores for p-values, got {n}")
    # the conformal survival at each distinct calibration score, ties counted: (1 + #{cal >= x}) / (n + 1), so
    # a score equal to every calibration score gets 1, not the smallest p-value
    xs = np.unique(cal)
    surv = (1.0 + n - np.searchsorted(cal, xs, side="left")) / (n + 1.0)
    p = np.interp(s, xs, surv, left=1.0, right=np.nan)
    k = max(2, int(np.ceil(tail * n)))
    u = cal[n - k]  # the tail's threshold: the k-th largest calibration score
    beta = float((cal[n - k:] - u).mean())
    if beta <= 0:
        beta = float(np.std(cal))
    beta = max(beta, min_scale) or 1.0
    p_u = float(surv[np.searchsorted(xs, u)])
    over = s > u
    p[over] = np.minimum(p_u * np.exp(-(s[over] - u) / beta), np.where(np.isnan(p[over]), 1.0, p[over]))
    return np.where(np.isnan(s), np.nan, np.clip(p, 1e-300, 1.0))


def combine_pvalues(P: np.ndarray, how: str = "cauchy") -> np.ndarray:
    """-log10 of the combined p-value of each row's per-block p-values (rows x blocks): higher = more anomalous.
    cauchy: the Cauchy combination (Liu & Xie 2020), T = mean of tan((1/2 - p) pi), p = P(Cauchy > T); valid
    under any dependence between the blocks and led by the smallest p (block p-values are capped at 0.99 here,
    so a block far inside its normal range cannot cancel another block's evidence); fisher: -2 sum log p against
    chi-square with 2B degrees of freedom (independent blocks); bonferroni: min(1, B min p). Computed in log
    space, so evidence far past the calibration keeps its order. A NaN is a block without data in that row
    (a modality that went silent): the row combines the blocks it has (B of them); a row with none is NaN."""
    from scipy.stats import chi2
    if how not in COMBINERS:
        raise ValueError(f"unknown combination {how!r} (known: {', '.join(COMBINERS)})")
    P = np.asarray(P, np.float64)
    have = np.isfinite(P)
    n = np.maximum(have.sum(1), 1)
    P = np.clip(np.where(have, P, 1.0), 1e-300, 1.0)
    if how == "cauchy":
        # tan((1/2 - p) pi) is 1 / (pi p) for small p, where float64 rounds 1/2 - p to 1/2 (p < 1e-16) and would
        # cap every stronger evidence at the same value; likewise P(Cauchy > T) = 1 / (pi T) for large T
        tiny = P < 1e-8
        t = np.where(tiny, 1.0 / (np.pi * np.where(tiny, P, 1.0)), np.tan((0.5 - np.minimum(P, 0.99)) * np.pi))
        T = np.where(have, t, 0.0).sum(1) / n
        big = T > 1e8
        log_p = np.where(big, -np.log(np.pi * np.where(big, T, 1.0)), np.log(np.arctan2(1.0, np.where(big, 1.0, T)) / np.pi))
    elif how == "fisher":
        log_p = chi2.logsf(-2.0 * np.log(P).sum(1), 2 * n)
    else:
        log_p = np.minimum(0.0, np.log(n) + np.log(P.min(1)))
    return np.where(have.any(1), -log_p / np.log(10.0), np.nan)


def windowed_pvalues(P: np.ndarray, end_s: np.ndarray, window_s: float) -> np.ndarray:
    """Each block's evidence accumulated over time, for the clips of one stream in time order (rows x blocks of
    p-values, each clip's end in seconds): row i's p-value of a block is Fisher's combination of that block's
    p-values of the clips ending within the last `window_s` seconds, clip i included (a block without data in a
    clip, NaN, is left out; a block with none in the window stays NaN). A block's persistent moderate evidence
    adds up (p 0.01 in 4 successive clips: 1e-4), one clip's is discounted (p 0.01 among three unremarkable clips:
    0.1). `window_s` 0, or shorter than the stride: every row as it is. Overlapping clips are not independent,
    so the result is a statistic, not a p-value: the alarm rule is calibrated on it as on any score."""
    from scipy.stats import chi2
    P = np.asarray(P, np.float64)
    t = np.asarray(end_s, np.float64)
    if P.ndim != 2 or len(t) != len(P):
        raise ValueError(f"p-values of shape {P.shape} for {len(t)} clip ends")
    if len(t) > 1 and (np.diff(t) < 0).any():
        raise ValueError("windowed p-values need the stream's clips in time order (end_s non-decreasing)")
    have = np.isfinite(P)
    logs = np.where(have, np.log(np.clip(np.where(have, P, 1.0), 1e-300, 1.0)), 0.0)
    i = np.arange(len(t))
    start = np.searchsorted(t, t - window_s, side="right") if window_s > 0 else i
    s, m = np.zeros(P.shape), np.zeros(P.shape)
    for d in range(int((i - start).max(initial=0)) + 1):  # the window's clips, this one first (a few at most)
        inside = (i - d >= start)[:, None]
        s += np.where(inside, logs[np.maximum(i - d, 0)], 0.0)
        m += np.where(inside, have[np.maximum(i - d, 0)], 0)
    out = np.exp(chi2.logsf(-2.0 * s, 2.0 * np.maximum(m, 1)))
    alone = (m == 1) & have  # the clip alone (or its block alone in the window): its own p-value, exactly
    out = np.where(alone & (i == start)[:, None], P, out)
    return np.where(m > 0, np.clip(out, 1e-300, 1.0), np.nan)


def _phase_groups(phase: np.ndarray):
    for ph in np.unique(phase):
        yield int(ph), np.flatnonzero(phase == ph)


class _Scaled:
    """Standardised columns with a floor on each column's scale (a tenth of the median scale of the columns
    that vary), so a column that is almost constant in normal data cannot dominate a distance. `standardise`
    False: centred only, for a block whose columns share one unit (`modalities.SHARED_UNIT`)."""

    def fit(self, V, standardise: bool = True):
        self.std_ = Standardize().fit(V)
        if not standardise:
            self.std_.scale_ = np.ones_like(self.std_.scale_)
            return self
        varying = self.std_.scale_[self.std_.scale_ != 1.0]
        floor = 0.1 * float(np.median(varying)) if len(varying) else 0.0
        self.std_.scale_ = np.maximum(self.std_.scale_, np.float32(floor))
        return self

    def transform(self, V):
        return self.std_.transform(V).astype(np.float64)

    def arrays(self) -> dict:
        return {"mean": self.std_.mean_, "scale": self.std_.scale_}

    @classmethod
    def from_arrays(cls, a: dict) -> "_Scaled":
        out = cls()
        out.std_ = Standardize()
        out.std_.mean_, out.std_.scale_ = a["mean"], a["scale"]
        return out


def _principal_axes(Z: np.ndarray, components: int) -> tuple[np.ndarray, np.ndarray]:
    """(centre, the first `components` principal axes) of the rows Z (at most columns, and rows - 1)."""
    k = max(1, min(components, Z.shape[1], len(Z) - 1))
    _, _, Vt = np.linalg.svd(Z - Z.mean(0), full_matrices=False)
    return Z.mean(0), Vt[:k]


class PhaseKNN:
    """A block's distance to normal clips of the same decoded phase: the mean distance (standardised columns;
    centred only, `standardise` False) to its k nearest neighbours in the phase's memory bank of normal training clips, over that bank's own
    typical (leave-one-out) k-NN distance, so phases of different spread share one scale. A phase with fewer
    than k + 1 clips in the bank uses the whole bank. A phase's scale is at least `spread_floor` times the whole
    bank's: a phase whose normal clips are nearly identical (fingers open, the arm at rest) must not turn the
    smallest difference into overwhelming evidence."""

    def __init__(self, k: int = 3, spread_floor: float = 0.0):
        self.k, self.spread_floor = k, spread_floor

    def _bank(self, ph: int) -> np.ndarray:
        rows = np.flatnonzero(self.bank_phase_ == ph)
        return rows if len(rows) > self.k else np.arange(len(self.bank_))

    def _knn(self, Z, bank_rows, skip_self=False):
        B = self.bank_[bank_rows]
        d2 = np.maximum((Z ** 2).sum(1)[:, None] + (B ** 2).sum(1)[None] - 2 * Z @ B.T, 0.0)
        d = np.sort(np.sqrt(d2), axis=1)
        d = d[:, 1:] if skip_self else d
        return d[:, :min(self.k, d.shape[1])].mean(1)

    def fit(self, V, phase, standardise: bool = True):
        self.scaler_ = _Scaled().fit(V, standardise)
        self.bank_, self.bank_phase_ = self.scaler_.transform(V), phase.astype(np.int64)
        loo = self._knn(self.bank_, np.arange(len(self.bank_)), skip_self=True)
        self.global_scale_ = float(np.median(loo)) or 1.0
        self.scale_ = {}
        for ph, rows in _phase_groups(self.bank_phase_):
            if len(rows) > self.k:
                own = float(np.median(self._knn(self.bank_[rows], rows, skip_self=True)))
                self.scale_[ph] = max(own, self.spread_floor * self.global_scale_) or self.global_scale_
        return self

    def score(self, V, phase):
        Z, phase = self.scaler_.transform(V), phase.astype(np.int64)
        out = np.zeros(len(Z))
        for ph, rows in _phase_groups(phase):
            out[rows] = self._knn(Z[rows], self._bank(ph)) / self.scale_.get(ph, self.global_scale_)
        return out

    def state(self):
        phases = sorted(self.scale_)
        return ({"k": self.k, "spread_floor": self.spread_floor, "phases": phases, "global_scale": self.global_scale_},
                {**{f"scaler.{k}": v for k, v in self.scaler_.arrays().items()}, "bank": self.bank_,
                 "bank_phase": self.bank_phase_, "phase_scale": np.array([self.scale_[p] for p in phases], np.float64)})

    @classmethod
    def from_state(cls, st, a):
        out = cls(st["k"], st.get("spread_floor", 0.0))
        out.scaler_ = _Scaled.from_arrays({"mean": a["scaler.mean"], "scale": a["scaler.scale"]})
        out.bank_, out.bank_phase_, out.global_scale_ = a["bank"], a["bank_phase"], st["global_scale"]
        out.scale_ = dict(zip(st["phases"], a["phase_scale"].tolist()))
        return out


class PhaseGauss:
    """A block against a Gaussian of normal clips of the same decoded phase: the standardised columns (centred
    only, `standardise` False) projected on the normal training clips' first `components` principal axes, where the score is the phase's Mahalanobis
    distance (Ledoit-Wolf shrunk covariance) per component, plus the squared residual off those axes over its
    normal mean (what the axes cannot show: a relation or a value normal clips never had). A phase with fewer
    than 5 clips uses the pooled Gaussian. Each phase's variance along each axis is at least `spread_floor`
    squared times the pooled one: a phase whose normal clips are nearly identical (fingers open, the first clip
    of a recording) must not turn the smallest difference into overwhelming evidence."""

    MIN_CLIPS = 5

    def __init__(self, components: int = 16, spread_floor: float = 0.0):
        self.components, self.spread_floor = components, spread_floor

    def _gauss(self, Y):
        from sklearn.covariance import LedoitWolf
        cov = LedoitWolf().fit(Y).covariance_ + np.diag(self.floor_var_)
        return Y.mean(0), np.linalg.inv(cov)

    def fit(self, V, phase, standardise: bool = True):
        self.scaler_ = _Scaled().fit(V, standardise)
        Z = self.scaler_.transform(V)
        self.center_, self.axes_ = _principal_axes(Z, self.components)
        Y, R = self._project(Z)
        # the residual's normal scale, at least a billionth of the block's spread: where the axes span every
        # direction normal clips vary in (a block of no more columns than components), the residual is rounding
        # noise, and rounding must not become evidence (it would differ between one clip and a batch)
        self.spe_ = max(float(R.mean()), 1e-9 * float(((Z - self.center_) ** 2).sum(1).mean())) or 1.0
        # a direction normal clips never vary along (a relation they never show) keeps a variance > 0: any
        # departure from it is then strong evidence, not a singular covariance
        self.floor_var_ = np.maximum(self.spread_floor ** 2 * Y.var(0), 1e-12)
        self.global_ = self._gauss(Y)
        self.phase_ = {ph: self._gauss(Y[rows]) for ph, rows in _phase_groups(phase.astype(np.int64))
                       if len(rows) >= self.MIN_CLIPS}
        return self

    def _project(self, Z):
        C = Z - self.center_
        Y = C @ self.axes_.T
        return Y, ((C - Y @ self.axes_) ** 2).sum(1)

    def score(self, V, phase):
        Y, R = self._project(self.scaler_.transform(V))
        out = np.zeros(len(Y))
        for ph, rows in _phase_groups(phase.astype(np.int64)):
            mu, prec = self.phase_.get(ph, self.global_)
            D = Y[rows] - mu
            out[rows] = np.einsum("ij,jk,ik->i", D, prec, D) / len(mu)
        return out + R / self.spe_

    def state(self):
        phases = sorted(self.phase_)
        arrays = {**{f"scaler.{k}": v for k, v in self.scaler_.arrays().items()}, "center": self.center_,
                  "axes": self.axes_, "global.mean": self.global_[0], "global.precision": self.global_[1]}
        for ph in phases:
            arrays[f"phase{ph}.mean"], arrays[f"phase{ph}.precision"] = self.phase_[ph]
        return {"components": self.components, "spread_floor": self.spread_floor, "phases": phases, "spe": self.spe_}, arrays

    @classmethod
    def from_state(cls, st, a):
        out = cls(st["components"], st.get("spread_floor", 0.0))
        out.scaler_ = _Scaled.from_arrays({"mean": a["scaler.mean"], "scale": a["scaler.scale"]})
        out.center_, out.axes_, out.spe_ = a["center"], a["axes"], st["spe"]
        out.global_ = (a["global.mean"], a["global.precision"])
        out.phase_ = {ph: (a[f"phase{ph}.mean"], a[f"phase{ph}.precision"]) for ph in st["phases"]}
        return out


def _inner_state(inner) -> tuple[dict, dict]:
    """An inner phase scorer's settings and arrays, as a part that wraps one (NextClip, ExternalTorque) saves them."""
    st, arrays = inner.state()
    return {"inner": type(inner).__name__, "inner_state": st}, {f"inner.{k}": v for k, v in arrays.items()}


def _inner_from_state(st: dict, a: dict):
    cls = {"PhaseKNN": PhaseKNN, "PhaseGauss": PhaseGauss}[st["inner"]]
    return cls.from_state(st["inner_state"], {k[6:]: v for k, v in a.items() if k.startswith("inner.")})


class NextClip:
    """Context across clips: this clip's features predicted from the previous clip's of its recording, the
    prediction's error scored by `inner` (a `PhaseKNN` / `PhaseGauss`: against the errors of normal clips of
    the same phase). The block's columns are [previous clip | this clip] (`pipeline.extract.sequence_block`).
    Both halves are standardised alike (this clip's scale) and projected on this clip's first `components`
    principal axes; a ridge regression (scikit-learn, `alpha` on the standardised axes) predicts this clip's
    coordinates from the previous clip's. A cup that falls between two clips, a person who leaves, a handover
    that stops moving: each is a clip unlike what the clip before it predicts, even when it resembles some
    other normal moment of the same phase."""

    def __init__(self, inner, components: int = 16, alpha: float = 1.0):
        self.inner, self.components, self.alpha = inner, components, alpha

    def _coords(self, V):
        half = V.shape[1] // 2
        Zp = (self.scaler_.transform(V[:, :half]) - self.center_) @ self.axes_.T
        Zc = (self.scaler_.transform(V[:, half:]) - self.center_) @ self.axes_.T
        return Zp, Zc

    def _residual(self, V):
        Zp, Zc = self._coords(V)
        return Zc - (Zp @ self.coef_.T + self.intercept_)

    def fit(self, V, phase, standardise: bool = True):
        from sklearn.linear_model import Ridge
        if V.shape[1] % 2:
            raise ValueError(f"{SEQUENCE}: the block's {V.shape[1]} columns are not [previous clip | this clip]")
        half = V.shape[1] // 2
        self.scaler_ = _Scaled().fit(V[:, half:], standardise)
        self.center_, self.axes_ = _principal_axes(self.scaler_.transform(V[:, half:]), self.components)
        Zp, Zc = self._coords(V)
        ridge = Ridge(alpha=self.alpha).fit(Zp, Zc)
        self.coef_, self.intercept_ = np.atleast_2d(ridge.coef_), np.atleast_1d(ridge.intercept_)
        self.inner.fit(self._residual(V), phase)
        return self

    def score(self, V, phase):
        return self.inner.score(self._residual(V), phase)

    def state(self):
        st, arrays = _inner_state(self.inner)
        return ({"components": self.components, "alpha": self.alpha, **st},
                {**arrays, **{f"scaler.{k}": v for k, v in self.scaler_.arrays().items()}, "center": self.center_,
                 "axes": self.axes_, "coef": self.coef_, "intercept": self.intercept_})

    @classmethod
    def from_state(cls, st, a):
        out = cls(_inner_from_state(st, a), st["components"], st["alpha"])
        out.scaler_ = _Scaled.from_arrays({"mean": a["scaler.mean"], "scale": a["scaler.scale"]})
        out.center_, out.axes_, out.coef_, out.intercept_ = a["center"], a["axes"], a["coef"], a["intercept"]
        return out


class ExternalTorque:
    """The robot's external torque as evidence: the joint torques (`effort`) predicted from what the arm did
    (`motion`: joint positions, velocities, finger positions and their rates, at the same instants) by a
    dynamics model learned on normal clips, and the prediction's residual scored by `inner` against normal clips
    of the same phase. What a Panda's own estimator (`tau_ext_hat_filtered`) does with the robot's identified
    model; learned here, so any arm that publishes JointState gives it. The model is a ridge regression
    (scikit-learn) on the standardised motion and `features` random Fourier features of it (an RBF kernel's
    approximation, Rahimi & Recht 2007: gravity and inertia are smooth functions of the pose and its rates); the
    residual of each joint is divided by its spread over the normal training instants. Per clip, each joint's
    log RMS and log peak residual go to `inner`. A collision, a joint fault, a cup that is not there to hold:
    each is a torque the motion does not explain."""

    def __init__(self, inner, points: int, effort_width: int, features: int = 256, alpha: float = 10.0, seed: int = 0):
        self.inner, self.points, self.effort_width = inner, points, effort_width
        self.features, self.alpha, self.seed = features, alpha, seed

    def _split(self, V):
        """[effort | motion] columns (FusedDetector hands both blocks over side by side)."""
        E, M = V[:, :self.effort_width], V[:, self.effort_width:]
        for name, B in ((EFFORT, E), (MOTION, M)):
            if B.shape[1] == 0 or B.shape[1] % self.points:
                raise ValueError(f"{name}: {B.shape[1]} columns are not {self.points} instants of equal width")
        return E, M

    def _instants(self, B):
        return B.reshape(len(B) * self.points, -1)

    def _basis(self, M):
        Z = (M - self.mean_) / self.scale_
        return np.hstack([np.sqrt(2.0 / self.features) * np.cos(Z @ self.omega_ + self.phase_shift_), Z])

    def _residual(self, Ee, Phi):
        """The torques at each instant less the model's prediction from the motion's basis `Phi`."""
        return Ee - Phi @ self.coef_.T - self.intercept_

    def _clip_features(self, R, clips: int):
        """Each joint's log RMS and log peak of the residuals R (instants x joints) in units of its normal spread."""
        R = (R / self.spread_).reshape(clips, self.points, -1)
        return np.hstack([0.5 * np.log(np.mean(R ** 2, 1) + 1e-12), np.log(np.abs(R).max(1) + 1e-12)])

    def fit(self, V, phase, standardise: bool = True):
        from sklearn.linear_model import Ridge
        E, M = self._split(V)
        Me, Ee = self._instants(M), self._instants(E)
        self.mean_, self.scale_ = Me.mean(0), Me.std(0)
        self.scale_[self.scale_ == 0] = 1.0
        rng = np.random.default_rng(self.seed)
        self.omega_ = rng.normal(size=(Me.shape[1], self.features)) / np.sqrt(Me.shape[1])
        self.phase_shift_ = rng.uniform(0, 2 * np.pi, self.features)
        Phi = self._basis(Me)
        ridge = Ridge(alpha=self.alpha).fit(Phi, Ee)
        self.coef_, self.intercept_ = np.atleast_2d(ridge.coef_), np.atleast_1d(ridge.intercept_)
        R = self._residual(Ee, Phi)
        self.spread_ = np.maximum(R.std(0), 1e-9)
        self.inner.fit(self._clip_features(R, len(V)), phase)
        return self

    def score(self, V, phase):
        E, M = self._split(V)
        R = self._residual(self._instants(E), self._basis(self._instants(M)))
        return self.inner.score(self._clip_features(R, len(V)), phase)

    def state(self):
        st, arrays = _inner_state(self.inner)
        return ({"points": self.points, "effort_width": self.effort_width, "features": self.features,
                 "alpha": self.alpha, "seed": self.seed, **st},
                {**arrays, "mean": self.mean_, "scale": self.scale_, "omega": self.omega_,
                 "phase_shift": self.phase_shift_, "coef": self.coef_, "intercept": self.intercept_,
                 "spread": self.spread_})

    @classmethod
    def from_state(cls, st, a):
        out = cls(_inner_from_state(st, a), st["points"], st["effort_width"], st["features"], st["alpha"], st["seed"])
        for k in ("mean", "scale", "omega", "phase_shift", "coef", "intercept", "spread"):
            setattr(out, f"{k}_", a[k])
        return out


class Watchdog:
    """Silence as evidence: each stream's longest gap (a `silence` column, seconds) against the gaps of normal
    clips, as a conformal p-value whose exponential tail falls at least as fast as one typical gap per
    e-fold (so a stream silent for a second where it publishes every 10 ms gets a vanishing p-value, and a
    late message or two little evidence); the block's p-value is the smallest over its streams times their
    number (Bonferroni). A stream normal clips never had (all NaN) is left out."""

    def fit(self, G):
        self.calibration_ = {}
        for c in range(G.shape[1]):
            g = G[:, c][np.isfinite(G[:, c])].astype(np.float64)
            if len(g) >= 2:
                self.calibration_[c] = g
        if not self.calibration_:
            raise ValueError("silence: no stream with at least 2 normal gap values to calibrate the watchdog on")
        return self

    def stream_pvalues(self, G) -> np.ndarray:
        P = np.full(G.shape, np.nan)
        for c, g in self.calibration_.items():
            P[:, c] = tail_pvalues(g, G[:, c], min_scale=float(np.median(g)))
        return P

    def pvalues(self, G):
        P = self.stream_pvalues(G)
        have = np.isfinite(P)
        m = have.sum(1)
        p = np.minimum(1.0, m * np.where(have, P, 1.0).min(1))
        return np.where(m > 0, p, np.nan)

    def state(self):
        cols = sorted(self.calibration_)
        return {"streams": cols}, {f"stream{c}": self.calibration_[c] for c in cols}

    @classmethod
    def from_state(cls, st, a):
        out = cls()
        out.calibration_ = {int(c): a[f"stream{c}"] for c in st["streams"]}
        return out


class FusedDetector(Detector):
    """One detector per modality block, fused by calibrated evidence instead of one reconstruction of their
    concatenation (where the widest block decides). `blocks` (name -> width, in column order) may hold:

    - `phase`: the online-decoded script position (one column): not scored; the `knn` and `gauss` scorers
      compare each block with normal clips of the same phase, on standardised columns (a block of one unit,
      `modalities.SHARED_UNIT`, as it is);
    - `silence`: each stream's longest gap, scored by the `Watchdog` (no training, calibrated on every normal
      training row);
    - `sequence` ([previous clip | this clip]): scored by `NextClip`; `effort` (the joint torques) with `motion`
      (what the arm did; not scored on its own): by `ExternalTorque`, at `motion_points` instants a clip;
    - any other block (vision, sensor, scene_graph, context): scored by `scorer` — `ae` (an autoencoder, as the
      one-modality models), `knn` (`PhaseKNN`) or `gauss` (`PhaseGauss`) — trained on the normal training rows
      of all but a held-out `calibration_share` of the recordings (`groups`; without groups, of the rows;
      seeded), whose scores are its calibration: every score becomes a p-value against them (`tail_pvalues`).
      `calibration_folds` K >= 2 (phase scorers only): cross-fitted instead — the units `groups` names
      (recordings, or participants: `pipeline.data.calibration_groups`) in K seeded folds, each fold's rows
      scored by the block's scorer fitted on the other folds, every normal training row's out-of-fold score
      the calibration, and the scorer kept fitted on all of them (Vovk's cross-conformal prediction): K + 1
      fits a block for ~1 / share times the calibration scores and all of the training rows in the scorer.

    `views` (`modalities.VIEWS`, e.g. `scene_mass`) are blocks computed from another block's columns
    (`VIEW_FUNCTIONS`), scored like any block by the phase scorer (`knn` / `gauss`), without columns of their
    own in X.

    The block p-values combine into one statistic (`combine`, see `combine_pvalues`), the score, so one
    modality's strong signal raises it without being diluted. A block without data in a row (NaN: the arm's
    topics stopped) is left out of that row's combination, never the row: the watchdog speaks for it. Each
    block is trained and calibrated on the rows where it is complete. `block_errors` gives each block's
    evidence, -log10 p: the block with the most is the one that fired."""

    name = "fused"
    SCORERS = ("ae", "knn", "gauss")

    def __init__(self, blocks: dict, combine: str = "cauchy", calibration_share: float = 0.3, scorer: str = "ae",
                 neighbours: int = 3, components: int = 16, spread_floor: float = 0.0, bottleneck=32, layers=1, dropout=0.1, lr=1e-3,
                 weight_decay=0.1, epochs=30, batch_size=32, patience=10, seed=0, progress=True,
                 threshold="percentile", percentile=95.0, k=3.0, motion_points: int = 64, views: tuple = (),
                 calibration_folds: int = 0, window_s: float = 0.0):
        super().__init__(threshold, percentile, k)
        if combine not in COMBINERS:
            raise ValueError(f"unknown combination {combine!r} (known: {', '.join(COMBINERS)})")
        if scorer not in self.SCORERS:
            raise ValueError(f"unknown block scorer {scorer!r} (known: {', '.join(self.SCORERS)})")
        if not 0 < calibration_share < 1:
            raise ValueError(f"calibration_share must lie in (0, 1), got {calibration_share}")
        self.blocks, self.combine, self.calibration_share = dict(blocks), combine, calibration_share
        if spread_floor < 0:
            raise ValueError(f"spread_floor must be >= 0, got {spread_floor}")
        self.scorer, self.neighbours, self.components, self.spread_floor = scorer, neighbours, components, spread_floor
        self.motion_points = motion_points
        if (EFFORT in self.blocks) != (MOTION in self.blocks):
            raise ValueError(f"the {EFFORT} block is scored against the {MOTION} block: a model needs both or neither")
        self.views = tuple(views)
        for v in self.views:
            if v not in VIEWS:
                raise ValueError(f"unknown view {v!r} (known: {', '.join(VIEWS)})")
            if VIEWS[v] not in self.blocks:
                raise ValueError(f"the {v} view is computed from the {VIEWS[v]} block, which the model lacks")
        if self.views and scorer == "ae":
            raise ValueError("views are scored by a phase scorer (knn or gauss), not by an autoencoder")
        if calibration_folds == 1 or calibration_folds < 0:
            raise ValueError(f"calibration_folds is 0 (a held-out share) or at least 2, got {calibration_folds}")
        if calibration_folds and scorer == "ae":
            raise ValueError("cross-fitted calibration (calibration_folds) is for the phase scorers (knn, gauss): "
                             "an autoencoder a fold and block would multiply the training time")
        self.calibration_folds = int(calibration_folds)
        if not np.isfinite(window_s) or window_s < 0:
            raise ValueError(f"window_s must be a number of seconds >= 0, got {window_s}")
        self.window_s = float(window_s)
        self.ae = dict(bottleneck=bottleneck, enc_layers=layers, dec_layers=layers, dropout=dropout, lr=lr,
                       weight_decay=weight_decay, epochs=epochs, batch_size=batch_size, patience=patience, seed=seed)
        self.progress = progress

    def describe(self) -> dict:
        return {"combine": self.combine, "calibration_share": self.calibration_share,
                "calibration_folds": self.calibration_folds, "window_s": self.window_s, "scorer": self.scorer,
                "neighbours": self.neighbours, "components": self.components, "spread_floor": self.spread_floor,
                "motion_points": self.motion_points, "views": "+".join(self.views),
                **{f"block_{k}": v for k, v in self.ae.items()}, **super().describe()}

    def _slices(self):
        i = 0
        for name, w in self.blocks.items():
            yield name, slice(i, i + w)
            i += w

    def scored_blocks(self) -> list[str]:
        return [b for b in self.blocks if b not in UNSCORED] + list(self.views)

    def _inputs(self, X):
        """(name, rows x columns) of each scored block in order, then of each view."""
        slices = dict(self._slices())
        for name, cols in slices.items():
            if name not in UNSCORED:
                yield name, self._block(name, cols, X)
        for v in self.views:
            yield v, VIEW_FUNCTIONS[v](X[:, slices[VIEWS[v]]])

    def _block(self, name, cols, X):
        """A scored block's columns; `effort` beside the `motion` it is predicted from."""
        if name != EFFORT:
            return X[:, cols]
        motion = dict(self._slices())[MOTION]
        return np.hstack([X[:, cols], X[:, motion]])

    def _phase(self, X):
        for name, cols in self._slices():
            if name == "phase":
                ph = X[:, cols.start]
                if not np.isfinite(ph).all():
                    raise ValueError("the phase column holds NaN: every clip needs its decoded phase")
                return ph.astype(np.int64)
        return np.zeros(len(X), np.int64)

    def _holdout(self, n: int, groups) -> np.ndarray:
        """True for the calibration rows: a seeded `calibration_share` of the recordings (or rows: without
        groups, or with a single recording to hold rows out of)."""
        rng = np.random.default_rng(self.ae["seed"])
        if groups is not None and len(set(np.asarray(groups).astype(str))) < 2:
            groups = None
        units, of_row = _units(n, groups)
        n_cal = int(round(self.calibration_share * len(units)))
        if n_cal < 1 or len(units) - n_cal < 1:
            raise ValueError(f"{len(units)} normal training {'recordings' if groups is not None else 'rows'} cannot "
                             f"give both training and calibration ones (calibration_share {self.calibration_share})")
        cal_units = rng.permutation(len(units))[:n_cal]
        return np.isin(of_row, cal_units)

    def _folds(self, n: int, groups) -> np.ndarray:
        """Each row's cross-fitting fold (0 .. calibration_folds - 1): the recordings (or rows, without groups)
        dealt into the folds in a seeded order."""
        rng = np.random.default_rng(self.ae["seed"])
        units, of_row = _units(n, groups)
        if len(units) < self.calibration_folds:
            raise ValueError(f"{len(units)} normal training {'recordings' if groups is not None else 'rows'} cannot "
                             f"fill {self.calibration_folds} cross-fitting folds (calibration_folds)")
        fold_of_unit = np.empty(len(units), np.int64)
        fold_of_unit[rng.permutation(len(units))] = np.arange(len(units)) % self.calibration_folds
        return fold_of_unit[of_row]

    def _fit(self, X, X_val, groups=None):
        X = np.asarray(X, np.float32)
        if X.ndim != 2 or sum(self.blocks.values()) != X.shape[1]:
            raise ValueError(f"blocks {self.blocks} add up to {sum(self.blocks.values())}, X has shape {X.shape}")
        phase = self._phase(X)
        folds = self._folds(len(X), groups) if self.calibration_folds else None
        cal = None if self.calibration_folds else self._holdout(len(X), groups)
        V = None if X_val is None else np.asarray(X_val, np.float32)
        self.parts_, self.calibration_ = {}, {}
        for name, B in self._inputs(X):
            if name == "silence":
                self.parts_[name] = Watchdog().fit(B)
                continue
            ok = np.isfinite(B).all(1)
            if folds is not None:  # cross-fitted: every row's score by the scorer fitted without its fold
                self.parts_[name] = self._fit_part(name, B[ok], phase[ok], V)
                scores = np.full(len(B), np.nan)
                for k in range(self.calibration_folds):
                    out, rest = ok & (folds == k), ok & (folds != k)
                    if out.sum() < 1 or rest.sum() < 2:
                        raise ValueError(f"{name}: cross-fitting fold {k} has {int(out.sum())} rows with complete "
                                         f"values and the others {int(rest.sum())}; it needs 1 and 2")
                    scores[out] = self._score(name, self._fit_part(name, B[rest], phase[rest], V), B[out], phase[out])
                self.calibration_[name] = scores[ok]
                continue
            fit, hold = ok & ~cal, ok & cal
            if fit.sum() < 2 or hold.sum() < 2:
                raise ValueError(f"{name}: {int(fit.sum())} training and {int(hold.sum())} calibration rows with "
                                 "complete values; each needs at least 2")
            self.parts_[name] = part = self._fit_part(name, B[fit], phase[fit], V)
            self.calibration_[name] = self._score(name, part, B[hold], phase[hold])
        self.history_ = {"train_loss": [], "val_loss": [],
                         "blocks": {k: d.history_ for k, d in self.parts_.items() if isinstance(d, Detector)}}

    def _fit_part(self, name, B, phase, V):
        """One block's scorer fitted on its normal rows B (their phases; V: the validation rows, for an
        autoencoder's early stopping)."""
        slices = dict(self._slices())
        if self.scorer == "ae" and name not in (SEQUENCE, EFFORT):
            part = FeatureAEDetector(**self.ae, blocks={name: B.shape[1]}, progress=self.progress)
            cols = slices[name]
            part._fit(B, None if V is None else V[:, cols][np.isfinite(V[:, cols]).all(1)])
            return part
        part = (PhaseKNN(self.neighbours, self.spread_floor) if self.scorer == "knn"
                else PhaseGauss(self.components, self.spread_floor))
        if name == SEQUENCE:
            part = NextClip(part, self.components)
        elif name == EFFORT:
            width = slices[name].stop - slices[name].start
            part = ExternalTorque(part, self.motion_points, width, seed=self.ae["seed"])
        return part.fit(B.astype(np.float64), phase, standardise=name not in SHARED_UNIT)

    def _score(self, name, part, B, phase):
        if isinstance(part, FeatureAEDetector):
            return part.decision_function(B)
        return part.score(B.astype(np.float64), phase)

    def _block_scores(self, X):
        """(name, rows with complete values, their scores) of each scored block, the watchdog's as ("silence",
        None, its gap columns)."""
        X = np.asarray(X, np.float32)
        phase = self._phase(X)
        for name, B in self._inputs(X):
            if name == "silence":
                yield name, None, B
                continue
            ok = np.isfinite(B).all(1)
            yield name, ok, self._score(name, self.parts_[name], B[ok], phase[ok]) if ok.any() else np.zeros(0)

    def block_pvalues(self, X) -> dict[str, np.ndarray]:
        """Each scored block's p-value per row (NaN where the block has no data in that row)."""
        out = {}
        for name, ok, s in self._block_scores(X):
            if ok is None:
                out[name] = self.parts_[name].pvalues(s)
                continue
            p = np.full(len(ok), np.nan)
            if ok.any():
                p[ok] = tail_pvalues(self.calibration_[name], s, log=True)
            out[name] = p
        return out

    def calibrate_blocks(self, X) -> dict[str, int]:
        """Re-calibrates every scored block (the watchdog keeps its gaps) on the normal clips `X`, e.g. of people
        the detector never saw: each block's p-values then say how unusual a clip is among those people, so a
        block that runs high for every new person (how they take the cup moves the fingers' timing) stops
        outvoting the others. The blocks' scorers stay as fitted. Returns the clips each block got; a block
        with fewer than 2 complete ones raises, naming it."""
        new = {}
        for name, ok, s in self._block_scores(X):
            if ok is None:
                continue
            if ok.sum() < 2:
                raise ValueError(f"{name}: {int(ok.sum())} calibration clips with complete values; it needs at least 2")
            new[name] = s
        self.calibration_.update(new)
        return {name: len(v) for name, v in new.items()}

    def decision_function(self, X):
        return combine_pvalues(np.column_stack(list(self.block_pvalues(X).values())), self.combine)

    def stream_block_pvalues(self, X, streams, end_s) -> dict[str, np.ndarray]:
        """`block_pvalues` with each block's evidence accumulated over the last `window_s` seconds of its stream
        (`windowed_pvalues`): `streams` names each row's recording, `end_s` its clip's end; rows in any order."""
        P = self.block_pvalues(X)
        if not self.window_s:
            return P
        names, M = list(P), np.column_stack(list(P.values()))
        out = np.full_like(M, np.nan)
        t = np.asarray(end_s, np.float64)
        _, of_row = np.unique(np.asarray(streams).astype(str), return_inverse=True)
        for g in range(of_row.max() + 1 if len(of_row) else 0):
            idx = np.flatnonzero(of_row == g)
            idx = idx[np.argsort(t[idx], kind="stable")]
            out[idx] = windowed_pvalues(M[idx], t[idx], self.window_s)
        return {b: out[:, j] for j, b in enumerate(names)}

    def stream_scores(self, X, streams, end_s) -> np.ndarray:
        """The scores of clips of whole recordings, each block's evidence accumulated over its stream's last
        `window_s` seconds before the blocks combine; with `window_s` 0, `decision_function`."""
        return combine_pvalues(np.column_stack(list(self.stream_block_pvalues(X, streams, end_s).values())),
                               self.combine)

    def block_errors(self, X) -> dict[str, np.ndarray]:
        return {name: -np.log10(p) for name, p in self.block_pvalues(X).items()}

    def to_state(self):
        arrays, parts = {}, {}
        for name, part in self.parts_.items():
            if isinstance(part, FeatureAEDetector):
                st, arr, _ = part.to_state()
            else:
                st, arr = part.state()
            parts[name] = st
            arrays.update({f"{name}/{k}": v for k, v in arr.items()})
            if name in self.calibration_:
                arrays[f"{name}/calibration"] = np.asarray(self.calibration_[name], np.float64)
        return ({"blocks": self.blocks, "combine": self.combine, "calibration_share": self.calibration_share,
                 "calibration_folds": self.calibration_folds, "window_s": self.window_s, "scorer": self.scorer,
                 "neighbours": self.neighbours,
                 "components": self.components, "spread_floor": self.spread_floor, "motion_points": self.motion_points,
                 "ae": self.ae, "parts": parts, "views": list(self.views)},
                arrays, None)

    @classmethod
    def from_state(cls, st, arrays, sk):
        det = cls(st["blocks"], st["combine"], st["calibration_share"], st.get("scorer", "ae"),
                  st.get("neighbours", 3), st.get("components", 16), st.get("spread_floor", 0.0),
                  **{("layers" if k == "enc_layers" else k): v for k, v in st["ae"].items() if k != "dec_layers"},
                  progress=False, motion_points=st.get("motion_points", 64), views=tuple(st.get("views", ())),
                  calibration_folds=st.get("calibration_folds", 0), window_s=st.get("window_s", 0.0))
        det.parts_, det.calibration_ = {}, {}
        for name, part in st["parts"].items():
            mine = {k[len(name) + 1:]: v for k, v in arrays.items() if k.startswith(f"{name}/")}
            if name == "silence":
                det.parts_[name] = Watchdog.from_state(part, mine)
            elif name == SEQUENCE:
                det.parts_[name] = NextClip.from_state(part, mine)
            elif name == EFFORT:
                det.parts_[name] = ExternalTorque.from_state(part, mine)
            elif det.scorer == "ae":
                det.parts_[name] = FeatureAEDetector.from_state(part, mine, None)
            else:
                det.parts_[name] = (PhaseKNN if det.scorer == "knn" else PhaseGauss).from_state(part, mine)
            if "calibration" in mine:
                det.calibration_[name] = mine["calibration"]
        return det


def _units(n: int, groups) -> tuple[np.ndarray, np.ndarray]:
    """(the units rows are held out by, each row's unit): the recordings `groups` names, or every row its own."""
    if groups is None:
        return np.arange(n), np.arange(n)
    return np.unique(np.asarray(groups).astype(str), return_inverse=True)


VIEW_FUNCTIONS = {SCENE_MASS: relation_mass}  # modalities.VIEWS -> how the view is computed from its block


DETECTOR_FORMAT = "madri-detector/1"
# the only types a detector's skops file may hold (the references' Pipeline: Standardize, then the estimator;
# skops trusts scikit-learn's own estimators and numpy by default)
SKOPS_TRUSTED = ("madri_core.detectors.Standardize", "sklearn.tree._tree.Tree")
