"""One contract for every detector (PyOD / scikit-learn style):

    det.fit(X_normal, X_val=None) -> det          trained on normal rows only
    det.decision_function(X) -> (n,) scores       higher = more anomalous
    det.save(path); Detector.load(path)

Learned statistics end in `_` and stay on the object. FeatureAEDetector is MADRI's model,
PixelAEDetector the full-video baseline, SklearnDetector the reference detectors."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import joblib
import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from .models.autoencoder import FeatureAutoencoder
from .models.pixel_autoencoder import PixelAutoencoder


class Detector:
    name = "detector"

    def fit(self, X, X_val=None) -> "Detector":
        raise NotImplementedError

    def decision_function(self, X) -> np.ndarray:
        raise NotImplementedError

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        joblib.dump(self, tmp)
        os.replace(tmp, path)
        return path

    @staticmethod
    def load(path: Path) -> "Detector":
        det = joblib.load(path)
        if not isinstance(det, Detector):
            raise ValueError(f"{path}: holds a {type(det).__name__}, not a MADRI detector")
        return det


def _finite(X: np.ndarray, what: str = "X") -> np.ndarray:
    X = np.asarray(X, dtype=np.float32)
    if X.ndim != 2:
        raise ValueError(f"{what} must be 2-D (rows x features), got shape {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError(f"{what} holds NaN or inf in {int((~np.isfinite(X)).any(1).sum())} rows: leave out "
                         "clips with incomplete modalities before fitting or scoring")
    return X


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
    """MLP autoencoder on standardised features (mean/std fitted on the training rows only).
    Score: mean absolute reconstruction error. `blocks` (name -> width, in column order) lets
    `block_errors` split the error by modality."""

    name = "feature_ae"

    def __init__(self, bottleneck=16, enc_layers=3, dec_layers=2, dropout=0.1, lr=1e-4, weight_decay=0.1,
                 epochs=30, batch_size=32, patience=10, seed=0, blocks: dict | None = None, progress=True):
        self.config = dict(bottleneck=bottleneck, enc_layers=enc_layers, dec_layers=dec_layers, dropout=dropout)
        self.train_cfg = TrainConfig(epochs, batch_size, lr, weight_decay, patience, seed)
        self.blocks = dict(blocks or {})
        self.progress = progress

    def _std(self, X):
        return torch.from_numpy((_finite(X) - self.mean_) / self.scale_)

    def fit(self, X, X_val=None):
        X = _finite(X, "training features")
        if len(X) < 2:
            raise ValueError(f"need at least 2 normal training rows, got {len(X)}")
        if self.blocks and sum(self.blocks.values()) != X.shape[1]:
            raise ValueError(f"blocks {self.blocks} add up to {sum(self.blocks.values())}, X has {X.shape[1]} columns")
        torch.manual_seed(self.train_cfg.seed)
        self.mean_ = X.mean(0)
        sd = X.std(0)
        self.scale_ = np.where(sd > 1e-6, sd, 1.0).astype(np.float32)  # constant columns stay unscaled
        self.net_ = FeatureAutoencoder(X.shape[1], **self.config)
        V = self._std(X_val) if X_val is not None and len(X_val) else None
        self.history_ = fit_epochs(self.net_, self._std(X), V, self.train_cfg, "autoencoder", self.progress)
        return self

    def decision_function(self, X):
        return _recon_error(self.net_, self._std(X), 256).numpy().astype(np.float64)

    def block_errors(self, X) -> dict[str, np.ndarray]:
        """Mean absolute error of each modality block per row: which modality raised the alarm."""
        E = _recon_error(self.net_, self._std(X), 256, reduce_dims=False).numpy()
        out, i = {}, 0
        for name, w in (self.blocks or {"all": E.shape[1]}).items():
            out[name] = E[:, i:i + w].mean(1)
            i += w
        return out


class SklearnDetector(Detector):
    """Reference detectors from scikit-learn on standardised features: iforest, ocsvm, pca
    (PCA reconstruction error, components explaining 90 % of the variance)."""

    KINDS = ("iforest", "ocsvm", "pca")

    def __init__(self, kind: str = "iforest", seed: int = 0):
        if kind not in self.KINDS:
            raise ValueError(f"unknown reference detector {kind!r}; choose one of {self.KINDS}")
        self.kind, self.seed, self.name = kind, seed, kind

    def fit(self, X, X_val=None):
        from sklearn.decomposition import PCA
        from sklearn.ensemble import IsolationForest
        from sklearn.svm import OneClassSVM
        X = _finite(X, "training features")
        self.mean_ = X.mean(0)
        sd = X.std(0)
        self.scale_ = np.where(sd > 1e-6, sd, 1.0)
        Z = (X - self.mean_) / self.scale_
        if self.kind == "iforest":
            self.model_ = IsolationForest(n_estimators=200, random_state=self.seed).fit(Z)
        elif self.kind == "ocsvm":
            self.model_ = OneClassSVM(gamma="scale", nu=0.1).fit(Z)
        else:
            self.model_ = PCA(n_components=min(0.9, len(Z) - 1) if len(Z) > 2 else 1, svd_solver="full",
                              random_state=self.seed).fit(Z)
        return self

    def decision_function(self, X):
        Z = (_finite(X) - self.mean_) / self.scale_
        if self.kind == "pca":
            R = self.model_.inverse_transform(self.model_.transform(Z))
            return np.abs(Z - R).mean(1)
        return -self.model_.score_samples(Z)


class PixelAEDetector(Detector):
    """The full-video baseline behind the same contract: X is (clips, 1, T, H, W) pixels (uint8, or float
    in [0, 1]); score = mean absolute pixel error."""

    name = "pixel_baseline"

    def __init__(self, channels=(16, 32, 64), lr=1e-3, epochs=30, batch_size=4, patience=10, seed=0,
                 weight_decay=0.0, progress=True):
        self.channels = tuple(channels)
        self.train_cfg = TrainConfig(epochs, batch_size, lr, weight_decay, patience, seed)
        self.progress = progress

    @staticmethod
    def _tensor(X) -> torch.Tensor:
        X = torch.as_tensor(X)
        if X.ndim != 5:
            raise ValueError(f"pixel clips must be shaped (clips, channels, T, H, W), got {tuple(X.shape)}")
        return X

    def fit(self, X, X_val=None):
        X = self._tensor(X)
        torch.manual_seed(self.train_cfg.seed)
        self.net_ = PixelAutoencoder(X.shape[1], self.channels)
        self.net_.check(X.shape)
        self.input_shape_ = tuple(X.shape[1:])
        V = self._tensor(X_val) if X_val is not None and len(X_val) else None
        self.history_ = fit_epochs(self.net_, X, V, self.train_cfg, "pixel autoencoder", self.progress)
        return self

    def decision_function(self, X):
        X = self._tensor(X)
        if tuple(X.shape[1:]) != self.input_shape_:
            raise ValueError(f"clips shaped {tuple(X.shape[1:])}, the detector was trained on {self.input_shape_}")
        return _recon_error(self.net_, X, self.train_cfg.batch_size).numpy().astype(np.float64)

    @torch.inference_mode()
    def reconstruct(self, X) -> np.ndarray:
        self.net_.eval()
        return self.net_(_as_float(self._tensor(X))).numpy()
