"""The collapse network (thesis §4.1.3, Fig. 17): inputs → n hidden (tansig) → 2 sigmoid outputs.

Output 1 is the collapse target (1 in the collapse region), output 2 its complement (thesis
§4.1.4). Inputs are standardised with the training split's mean and standard deviation (the
``mapminmax`` step of MATLAB's nprtool, here as z-scores); both live in the weight file.

Files: ``<name>.pt`` holds a plain tensor dict (``torch.load(weights_only=True)`` safe) and
``<name>.json`` the metadata (feature settings, seed, data hash, split metrics, confusion matrix).
Online inference runs on numpy copies of the weights (:class:`Detector`): tens of µs per window.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.collapse_detector.features import FeatureExtractor, FeatureSettings, RobustState

PACKAGE_DIR = Path(__file__).resolve().parent
DEFAULT_MODEL = PACKAGE_DIR / "models" / "default.pt"
THESIS_MODEL = PACKAGE_DIR / "models" / "thesis.pt"


def build_net(dim: int, hidden: int):  # -> torch.nn.Module
    import torch
    from torch import nn

    class CollapseNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("mu", torch.zeros(dim))
            self.register_buffer("sd", torch.ones(dim))
            self.hidden = nn.Linear(dim, hidden)
            self.out = nn.Linear(hidden, 2)

        def forward(self, x):
            return torch.sigmoid(self.out(torch.tanh(self.hidden((x - self.mu) / self.sd))))

    return CollapseNet()


class ModelError(Exception):
    """A model file that cannot be used (one-line message naming the file)."""


def neuron_layer(w: np.ndarray, p: np.ndarray, b: np.ndarray, f) -> np.ndarray:
    """A layer of the thesis's artificial neurons, eq. 74–76: n = w_1·p_1 + … + w_R·p_R + b (eq. 74), as
    n = W·p + b (eq. 75), output a = f(W·p + b) (eq. 76); rows of ``p`` are inputs, one output row each."""
    return f(p @ w.T + b)


def _logsig(n: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-n))


@dataclass
class Detector:
    """Numpy forward pass of a trained network plus its feature extractor."""

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    mu: np.ndarray
    sd: np.ndarray
    settings: FeatureSettings
    meta: dict[str, Any]
    name: str

    def __post_init__(self) -> None:
        self.extractor = FeatureExtractor(self.settings)

    def outputs(self, features: np.ndarray) -> np.ndarray:
        """[W, 2] network outputs for feature rows [W, d]."""
        z = (np.atleast_2d(features) - self.mu) / self.sd
        h = neuron_layer(self.w1, z, self.b1, np.tanh)  # hidden layer, eq. 76 with f = tanh
        return neuron_layer(self.w2, h, self.b2, _logsig)  # the sigmoid output neurons (thesis §4.1.1)

    def new_state(self, n: int) -> RobustState | None:
        """The per-pack feature history of ``n`` packs (None for the stateless thesis/rich sets)."""
        return RobustState(n) if self.settings.stateful else None

    def window_outputs(self, v: np.ndarray, i: np.ndarray | None = None, state: RobustState | None = None,
                       rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(features, outputs) of voltage (and current) windows [W, N] (rows of ``state`` for the robust set)."""
        f = self.extractor(v, i, state, rows)
        return f, self.outputs(f)


def save_model(path: Path, net, settings: FeatureSettings, meta: dict[str, Any]) -> None:
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().clone().cpu() for k, v in net.state_dict().items()}
    torch.save(sd, path)
    full = {"format": "hpr-collapse-mlp-1", "features": settings.model_dump(), **meta}
    path.with_suffix(".json").write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")


def model_files(path: Path | str | None = None) -> tuple[Path, Path]:
    """(weights, metadata) of the model at ``path`` (default: the shipped default model)."""
    weights = Path(path) if path is not None else DEFAULT_MODEL
    return weights, weights.with_suffix(".json")


def check_model_files(path: Path | str | None = None) -> None:
    """ModelError unless the weight file and its metadata look right — what a start-up check can see
    without importing torch: both files there, the weights a zip archive (``torch.save``'s format),
    the metadata's feature settings valid. Only :func:`load_model` can tell the weights themselves."""
    import zipfile

    weights, meta = model_files(path)
    for f in (weights, meta):
        if not f.is_file():
            raise ModelError(f"{f}: model file not found")
    if not zipfile.is_zipfile(weights):
        raise ModelError(f"{weights}: not a collapse model (not a torch.save archive)")
    try:
        FeatureSettings.model_validate(json.loads(meta.read_text())["features"])
    except Exception as exc:  # noqa: BLE001 - any unreadable metadata is one line for the user
        raise ModelError(f"{meta}: not a collapse model's metadata ({type(exc).__name__}: {exc})".splitlines()[0]) \
            from None


def load_model(path: Path | str | None = None) -> Detector:
    """Load ``path`` (default: the shipped default model) into a numpy :class:`Detector`."""
    import torch

    path, meta_path = model_files(path)
    try:
        meta = json.loads(meta_path.read_text())
        settings = FeatureSettings.model_validate(meta["features"])
        sd = torch.load(path, weights_only=True, map_location="cpu")
        arr = {k: v.numpy().astype(np.float64) for k, v in sd.items()}
        det = Detector(
            arr["hidden.weight"], arr["hidden.bias"], arr["out.weight"], arr["out.bias"], arr["mu"], arr["sd"],
            settings, meta, meta.get("name", path.stem),
        )
    except FileNotFoundError as exc:
        raise ModelError(f"{exc.filename}: model file not found") from None
    except Exception as exc:  # noqa: BLE001 - any unreadable model is one line for the user
        raise ModelError(f"{path}: not a collapse model ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    if det.w1.shape[1] != settings.dim:
        raise ModelError(f"{path}: weights take {det.w1.shape[1]} inputs, features give {settings.dim}")
    return det
