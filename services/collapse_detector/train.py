"""Training (thesis §4.1.2–4.1.4, Table 8): seeded 70/15/15 split, minibatch optimisation of the MSE.

The thesis trains with MATLAB's nprtool and reports the MSE over both outputs; here the loss is
the same MSE. The grid gives ~1.3 M windows, mostly redundant stable-region ones, so each step
uses a minibatch drawn without replacement from a seeded permutation of the training split:
8192 windows for the first-order optimisers, 65 536 for LBFGS and Rprop (which need
low-noise gradients). Training is deterministic for a given seed: torch runs single-threaded
and the initial weights and batch order come from the seed. Model selection: the weights with
the lowest validation MSE (checked every ``EVAL_EVERY`` steps on the whole validation split)
are kept — MATLAB's early stopping on the validation split.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.collapse_detector.data import FIELD_CASES, Dataset
from services.collapse_detector.features import COLLAPSE_SOC, ROBUST_COLLAPSE_SOC, FeatureSettings

SPLIT = (0.70, 0.15, 0.15)  # thesis §4.1.4

# name → (torch optimiser factory, iterations). Learning rates: the usual defaults scaled for
# full-batch training of a small tanh/sigmoid MLP on z-scored inputs.
OPTIMIZERS: dict[str, tuple[Callable[[Any], Any], int, int]] = {}  # name → (factory, steps, batch)
EVAL_EVERY = 20
ROBUST_ITERATIONS = 1000  # Adam steps of the robust model (its data is larger and harder than the grid's)


@dataclass(frozen=True)
class Recipe:
    """How a feature set's model is trained when no option says otherwise (``hpr collapse train``).

    The one place the defaults live: each recipe reproduces the shipped model of that feature set
    (models/default.json for ``robust``, models/rich.json, models/thesis.json; a test compares
    them with the metadata recorded when the model was trained)."""

    hidden: int  # hidden neurons n (thesis Table 8: 10…60)
    optimizer: str = "adam"
    seed: int = 0
    collapse_soc: float = COLLAPSE_SOC  # features.py: the collapse region SOC ≤ this
    iterations: int | None = None  # None: the optimiser's own step count (OPTIMIZERS)
    field_cases: int = FIELD_CASES  # robust only: field-like discharges besides the grid (data.py)
    augment_seed: int | None = None  # grid data only: measured copies of every window


DEFAULT_FEATURES = "robust"  # the shipped default model's feature set (models/default.json, chosen_by)
RECIPES: dict[str, Recipe] = {
    "robust": Recipe(hidden=30, collapse_soc=ROBUST_COLLAPSE_SOC, iterations=ROBUST_ITERATIONS),
    "rich": Recipe(hidden=20),
    "thesis": Recipe(hidden=20),
}


# name → (default steps, minibatch): the step counts and batches of the module docstring
OPTIMIZER_STEPS: dict[str, tuple[int, int]] = {
    "lbfgs": (60, 65536), "adam": (600, 8192), "rmsprop": (600, 8192), "rprop": (200, 65536),
    "sgd": (600, 8192), "sgd_momentum": (600, 8192), "adagrad": (600, 8192),
}
OPTIMIZER_NAMES = tuple(OPTIMIZER_STEPS)


def _register_optimizers() -> None:
    import torch

    factories: dict[str, Callable[[Any], Any]] = {
        "lbfgs": lambda p: torch.optim.LBFGS(p, lr=1.0, max_iter=1, history_size=20, line_search_fn="strong_wolfe"),
        "adam": lambda p: torch.optim.Adam(p, lr=0.02),
        "rmsprop": lambda p: torch.optim.RMSprop(p, lr=0.005),
        "rprop": lambda p: torch.optim.Rprop(p, lr=0.01),
        "sgd": lambda p: torch.optim.SGD(p, lr=2.0),
        "sgd_momentum": lambda p: torch.optim.SGD(p, lr=0.5, momentum=0.9),
        "adagrad": lambda p: torch.optim.Adagrad(p, lr=0.1),
    }
    OPTIMIZERS.update({k: (f, *OPTIMIZER_STEPS[k]) for k, f in factories.items()})


def recipe_iterations(r: Recipe) -> int:
    """The optimiser steps a recipe trains for (its own, else the optimiser's default)."""
    return r.iterations if r.iterations is not None else OPTIMIZER_STEPS[r.optimizer][0]


def split_indices(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeded random 70/15/15 split of ``n`` windows (train, validation, test)."""
    perm = np.random.default_rng(seed).permutation(n)
    a = int(round(SPLIT[0] * n))
    b = a + int(round(SPLIT[1] * n))
    return np.sort(perm[:a]), np.sort(perm[a:b]), np.sort(perm[b:])


@dataclass
class TrainResult:
    net: Any
    metrics: dict[str, Any]
    seconds: float
    history: list[float] = field(default_factory=list)


def confusion(pred: np.ndarray, target: np.ndarray) -> dict[str, int]:
    """Counts for output 1 thresholded at 0.5 against the collapse target."""
    p, t = pred >= 0.5, target >= 0.5
    return {"tp": int((p & t).sum()), "fp": int((p & ~t).sum()), "fn": int((~p & t).sum()), "tn": int((~p & ~t).sum())}


def train(
    ds: Dataset,
    settings: FeatureSettings,
    hidden: int = 20,
    optimizer: str = "lbfgs",
    seed: int = 0,
    iterations: int | None = None,
    progress: bool = False,
) -> TrainResult:
    import torch

    from services.collapse_detector.model import build_net

    if not OPTIMIZERS:
        _register_optimizers()
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {optimizer!r} (choose from {', '.join(OPTIMIZERS)})")
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    x_all = ds.inputs(settings)
    y_all = ds.target
    tr, va, te = split_indices(len(x_all), seed)
    net = build_net(settings.dim, hidden)
    mu = x_all[tr].mean(axis=0)
    sd = x_all[tr].std(axis=0)
    sd[sd == 0] = 1.0
    net.mu.copy_(torch.tensor(mu, dtype=torch.float32))
    net.sd.copy_(torch.tensor(sd, dtype=torch.float32))
    xs = {k: torch.tensor(x_all[ix], dtype=torch.float32) for k, ix in (("train", tr), ("val", va), ("test", te))}
    ys = {k: torch.tensor(y_all[ix], dtype=torch.float32) for k, ix in (("train", tr), ("val", va), ("test", te))}
    factory, default_iters, batch = OPTIMIZERS[optimizer]
    iters = iterations or default_iters
    opt = factory(net.parameters())
    order = torch.randperm(len(tr), generator=torch.Generator().manual_seed(seed))
    pos = 0
    xb = yb = None

    def closure():
        opt.zero_grad()
        loss = torch.mean((net(xb) - yb) ** 2)
        loss.backward()
        return loss

    best = (float("inf"), None)
    history: list[float] = []
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=iters, desc=f"train {optimizer} n={hidden}", unit="it", leave=False)
    for it in range(iters):
        if pos + batch > len(order):
            pos = 0
        ix = order[pos : pos + batch]
        pos += batch
        xb, yb = xs["train"][ix], ys["train"][ix]
        opt.step(closure)
        if (it + 1) % EVAL_EVERY == 0 or it + 1 == iters:
            with torch.no_grad():
                v = torch.mean((net(xs["val"]) - ys["val"]) ** 2).item()
            history.append(v)
            if v < best[0]:
                best = (v, {k: t.clone() for k, t in net.state_dict().items()})
            if bar is not None:
                bar.set_postfix(val_mse=f"{v:.4f}")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    if best[1] is not None:
        net.load_state_dict(best[1])
    metrics: dict[str, Any] = {"optimizer": optimizer, "hidden": hidden, "iterations": iters, "batch": batch,
                               "seed": seed}
    with torch.no_grad():
        for k in ("train", "val", "test"):
            out = net(xs[k])
            metrics[f"{k}_mse"] = float(torch.mean((out - ys[k]) ** 2))
            o1 = out[:, 0].numpy()
            metrics[f"{k}_accuracy"] = float(((o1 >= 0.5) == (ys[k][:, 0].numpy() >= 0.5)).mean())
            metrics[f"{k}_confusion"] = confusion(o1, ys[k][:, 0].numpy())
        out = net(torch.tensor(x_all, dtype=torch.float32))[:, 0].numpy()
    metrics["all_accuracy"] = float(((out >= 0.5) == (y_all[:, 0] >= 0.5)).mean())
    metrics["all_confusion"] = confusion(out, y_all[:, 0])
    metrics["sizes"] = {"train": len(tr), "val": len(va), "test": len(te)}
    return TrainResult(net, metrics, seconds, history)


GRID_RECIPE = "thesis grid (services/collapse_detector/profiles.py), SOC 1 → cutoff, Ts 0.01 s"


def training_metadata(ds: Dataset, settings: FeatureSettings, result: TrainResult, gen_seconds: float,
                      name: str, recipe: str = GRID_RECIPE) -> dict[str, Any]:
    """Everything needed to reproduce a model: data recipe and hash, seed, optimiser, metrics."""
    import torch

    from models.battery import DEFAULT_PACK, SOC_C_FLOOR

    return {
        "name": name,
        "seed": result.metrics["seed"],
        "data": {
            "recipe": recipe,
            "profiles": len(ds.profiles),
            "windows": int(len(ds.soc)),
            "collapse_fraction": float(ds.target[:, 0].mean()),
            "sha256": ds.digest(),
            "pack": DEFAULT_PACK.model_dump(),
            "soc_c_floor": SOC_C_FLOOR,
            "generation_seconds": round(gen_seconds, 3),
        },
        "training": {k: v for k, v in result.metrics.items() if not k.endswith(("_confusion", "_mse", "_accuracy"))}
        | {"seconds": round(result.seconds, 3), "torch": torch.__version__, "split": list(SPLIT)},
        "metrics": {k: v for k, v in result.metrics.items() if k.endswith(("_mse", "_accuracy"))},
        "confusion": {k: v for k, v in result.metrics.items() if k.endswith("_confusion")},
    }


def table8(ds: Dataset, settings: FeatureSettings, optimizers: list[str], hiddens: list[int], seed: int,
           progress: bool = True) -> list[dict[str, Any]]:
    """Thesis Table 8 with torch optimisers: validation MSE and training time per (optimiser, n)."""
    if not OPTIMIZERS:
        _register_optimizers()
    rows = []
    for opt in optimizers:
        row: dict[str, Any] = {"algorithm": opt}
        for n in hiddens:
            r = train(ds, settings, hidden=n, optimizer=opt, seed=seed, progress=progress)
            row[f"n{n}_mse"] = round(r.metrics["val_mse"], 6)
            row[f"n{n}_s"] = round(r.seconds, 2)
            row[f"n{n}_acc"] = round(r.metrics["test_accuracy"], 4)
        rows.append(row)
    return rows


def table8_markdown(rows: list[dict[str, Any]], hiddens: list[int], thesis_csv: str | None) -> str:
    lines = ["| algorithm | " + " | ".join(f"n={n} MSE (s)" for n in hiddens) + " |",
             "|---|" + "---|" * len(hiddens)]
    for r in rows:
        lines.append(f"| torch {r['algorithm']} | " + " | ".join(
            f"{r[f'n{n}_mse']:.4f} ({r[f'n{n}_s']:.1f} s, acc {100 * r[f'n{n}_acc']:.1f} %)" for n in hiddens) + " |")
    if thesis_csv:
        import csv
        import io

        for t in csv.DictReader(io.StringIO(thesis_csv)):
            cells = [f"{float(t[f'n{n}_mse']):.4f} ({t[f'n{n}_s']} s)" if f"n{n}_mse" in t else "—" for n in hiddens]
            lines.append(f"| thesis {t['algorithm']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


REDUCED_MIN_AMPLITUDE_A = 8.0  # the reduced recipe: thesis-grid profiles of 8, 9 and 10 A only
PROBE_POINTS = 16


REDUCED_FIELD_CASES = 12  # the robust recipe's reduced run: these field cases plus the 8–10 A grid
REDUCED_RECORDING_S = 20.0


def reduced_reproduction(settings: FeatureSettings, hidden: int, optimizer: str, seed: int,
                         workers: int = 2, augment_seed: int | None = None,
                         iterations: int | None = None) -> dict[str, Any]:
    """A cheap exact re-run of the pipeline (data generation + training) recorded in the metadata.

    The full grid takes ~40 s to regenerate; the same code on the 8–10 A profiles takes a few
    seconds, so a test can re-run it and compare the data hash and the network outputs on fixed
    probe inputs with what was recorded when the shipped model was trained.
    """
    from services.collapse_detector.data import generate, generate_randomized, training_cases
    from services.collapse_detector.loads import record_closed_loop
    from services.collapse_detector.profiles import thesis_grid

    profiles = [p for p in thesis_grid() if p.amplitude_a >= REDUCED_MIN_AMPLITUDE_A]
    if settings.kind == "robust":
        cases = training_cases(seed, record_closed_loop(REDUCED_RECORDING_S), REDUCED_FIELD_CASES, profiles)
        ds = generate_randomized(cases, workers=workers, collapse_soc=settings.collapse_soc)
    else:
        ds = generate(profiles, settings=settings, workers=workers, augment_seed=augment_seed)
    res = train(ds, settings, hidden=hidden, optimizer=optimizer, seed=seed, iterations=iterations)
    probe = probe_inputs(ds, settings)
    import torch

    with torch.no_grad():
        out = res.net(torch.tensor(probe, dtype=torch.float32)).numpy()
    return {"min_amplitude_a": REDUCED_MIN_AMPLITUDE_A, "windows": int(len(ds.soc)), "data_sha256": ds.digest(),
            "val_mse": res.metrics["val_mse"], "probe_outputs": [round(float(x), 6) for x in out[:, 0]]}


def probe_inputs(ds: Dataset, settings: FeatureSettings) -> np.ndarray:
    """Fixed probe rows: evenly spaced windows of the data set (deterministic given the data)."""
    x = ds.inputs(settings)
    return x[np.linspace(0, len(x) - 1, PROBE_POINTS).astype(np.int64)]
