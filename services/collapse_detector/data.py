"""Training data: the thesis grid (and the domain-randomized field set) discharged through the pack model.

``generate`` — the thesis grid on the nominal pack (the thesis and rich models).
``generate_randomized`` — the robust model's data: the thesis grid on randomized packs plus field-like
loads (cases.py, loads.py), every window measured through a randomized sensor chain (sensors.py).

Each profile runs from SOC 1 to the pack cutoff (services/sim/battery.py) at Ts = 0.01 s.
Windows follow Algorithm 1 (N = 200, advancing by N − 1); a window's target is 1 ("collapse")
when the SOC at its last sample is ≤ ``collapse_soc`` (10 %) and 0 otherwise, with the complement
as the second target (thesis §4.1.1, Fig. 15). All rich features are computed (the thesis
feature is one of their columns), so one generation serves every model.
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from models.battery import DEFAULT_PACK, PackParams, discharge_batch
from services.collapse_detector.features import RICH_NAMES, ROBUST_NAMES, FeatureExtractor, FeatureSettings
from services.collapse_detector.profiles import TS, Profile, grid_chunks, thesis_grid
from services.collapse_detector.sensors import draw_chain, measure

COLLAPSE_SOC_DEFAULT = FeatureSettings().collapse_soc
RANDOMIZED_RECIPE = ("domain-randomized (data.training_cases): the thesis grid plus {field} field loads (drive, "
                     "closed-loop recording, telegraph, ramp, rest) on packs with capacity ±10 %, resistances "
                     "×0.8–1.3, capacitances ±20 %, OCV ±1 %, SOC {soc0[0]}–{soc0[1]} (≤ {hours} h) → cutoff, "
                     "measured through the io_bridge chain (sensors.py), seed {seed}")


@dataclass
class Dataset:
    features: np.ndarray  # [W, 8] rich features (float64)
    soc: np.ndarray  # [W] SOC at each window's last sample
    profile: np.ndarray  # [W] profile index
    collapse_soc: float
    profiles: list
    names: tuple[str, ...] = RICH_NAMES

    @property
    def target(self) -> np.ndarray:
        """[W, 2]: (collapse, complement) — thesis §4.1.4."""
        t1 = (self.soc <= self.collapse_soc).astype(np.float32)
        return np.column_stack([t1, 1.0 - t1])

    def inputs(self, settings: FeatureSettings) -> np.ndarray:
        return self.features[:, [self.names.index(n) for n in settings.names]]

    def digest(self) -> str:
        """SHA-256 of the features and SOCs rounded to 1e-6 (float64 little-endian) — the metadata's data hash.

        Rounding makes the hash independent of last-bit differences between numpy's SIMD exp
        implementations on different CPUs."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(np.round(self.features, 6), dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(np.round(self.soc, 6), dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.profile, dtype="<i8").tobytes())
        return h.hexdigest()


def _generate_part(profiles: list[Profile], params: PackParams, window: int, stride: int,
                   augment_seed: int | None = None) -> tuple[np.ndarray, ...]:
    settings = FeatureSettings(kind="rich", window=window, stride=stride)
    if stride != window - 1:
        raise ValueError("data generation needs windows that share one sample (stride = N − 1, Algorithm 1)")
    ext = FeatureExtractor(settings)
    p = len(profiles)
    prev_v = np.zeros((p, stride))
    prev_i = np.zeros((p, stride))
    have = np.zeros(p, dtype=bool)
    feats: list[np.ndarray] = []
    socs: list[np.ndarray] = []
    rows_out: list[np.ndarray] = []
    if augment_seed is not None:
        # per-profile measurement chain (sensors.py: pin noise, gain errors, LEM offset ±12.5 mV)
        arng = np.random.default_rng([augment_seed, *(hash_profile(p_) for p_ in profiles)])
        chain = draw_chain(arng, p)
        prev_vm = np.zeros((p, stride))
        prev_im = np.zeros((p, stride))

    def on_block(rows: np.ndarray, start: int, i: np.ndarray, v: np.ndarray, soc: np.ndarray, n_valid: np.ndarray):
        # block b = samples [b·stride, (b+1)·stride); window b−1 = previous block + this block's first sample
        ready = rows[have[rows]]
        if ready.size:
            sel = have[rows]
            wv = np.concatenate([prev_v[ready], v[sel, :1]], axis=1)
            wi = np.concatenate([prev_i[ready], i[sel, :1]], axis=1)
            feats.append(ext(wv, wi))
            socs.append(soc[sel, 0].copy())
            rows_out.append(ready.copy())
        if augment_seed is not None:
            vm, im = measure(arng, v, i, chain.rows(rows))
            if ready.size:
                feats.append(ext(np.concatenate([prev_vm[ready], vm[sel, :1]], axis=1),
                                 np.concatenate([prev_im[ready], im[sel, :1]], axis=1)))
                socs.append(soc[sel, 0].copy())
                rows_out.append(ready + p)  # augmented copies: profile index + P
        full = n_valid == v.shape[1]
        have[rows] = full
        prev_v[rows[full]] = v[full]
        prev_i[rows[full]] = i[full]
        if augment_seed is not None:
            prev_vm[rows[full]] = vm[full]
            prev_im[rows[full]] = im[full]

    chunk = stride * 64
    discharge_batch(grid_chunks(profiles, chunk), TS, params, 1.0, record=False, on_chunk=on_block, block_steps=stride)
    if not feats:
        return np.empty((0, len(RICH_NAMES))), np.empty(0), np.empty(0, dtype=np.int64)
    return np.concatenate(feats), np.concatenate(socs), np.concatenate(rows_out)


def hash_profile(p: Profile) -> int:
    """A stable integer per profile (seeds its augmentation noise independently of grouping)."""
    return int(hashlib.sha256(p.name.encode()).hexdigest()[:8], 16)


def balanced_groups(costs: list[float], workers: int) -> list[list[int]]:
    """Indices split into at most ``workers`` non-empty groups of similar total cost (largest first, each
    to the least loaded group), so the worker processes finish together."""
    groups: list[list[int]] = [[] for _ in range(max(1, workers))]
    load = [0.0] * len(groups)
    for j in sorted(range(len(costs)), key=lambda j: -costs[j]):
        g = int(np.argmin(load))
        groups[g].append(j)
        load[g] += costs[j]
    return [g for g in groups if g]


def _expected_steps(p: Profile) -> float:
    mean = p.amplitude_a if p.shape == "constant" else p.amplitude_a / 2.0
    return 1.0 / mean


def generate(
    profiles: list[Profile] | None = None,
    params: PackParams = DEFAULT_PACK,
    settings: FeatureSettings | None = None,
    workers: int = 1,
    augment_seed: int | None = None,
) -> Dataset:
    """Discharge ``profiles`` (default: the thesis grid) and return every window's features, SOC and origin.

    ``workers`` > 1 splits the profiles into groups of equal expected length (∝ 1/mean current)
    run in separate processes; the result is ordered by (profile, window) either way, so it and
    its digest do not depend on ``workers``.

    ``augment_seed``: also emit every window as *measured* (sensors.py: noise, transducer offset,
    10-bit quantisation; σ and offset drawn per profile), as extra rows with profile index + P, so
    the network learns what the real signal chain delivers. Clean rows are kept.
    """
    profiles = thesis_grid() if profiles is None else profiles
    settings = settings or FeatureSettings()
    groups = balanced_groups([_expected_steps(p) for p in profiles], workers)
    args = [([profiles[j] for j in g], params, settings.window, settings.stride, augment_seed) for g in groups]
    if len(groups) == 1:
        parts = [_generate_part(*args[0])]
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(len(groups), mp_context=mp.get_context("fork")) as pool:
            parts = list(pool.map(_generate_part, *zip(*args, strict=True)))
    f_all, s_all, p_all, w_all = [], [], [], []
    for g, (f, s, r) in zip(groups, parts, strict=True):
        r = r.astype(np.int64)
        aug = r >= len(g)
        glob = np.asarray(g, dtype=np.int64)[np.where(aug, r - len(g), r)] + aug * len(profiles)
        # window order within a profile = emission order
        f_all.append(f)
        s_all.append(s)
        p_all.append(glob)
        w_all.append(np.arange(len(glob)))
    f = np.concatenate(f_all)
    s = np.concatenate(s_all)
    pidx = np.concatenate(p_all)
    emit = np.concatenate([w + (k << 40) for k, w in enumerate(w_all)])
    order = np.lexsort((emit, pidx))
    return Dataset(f[order], s[order], pidx[order], settings.collapse_soc, profiles)


# --- the robust model's data: domain-randomized discharges ------------------------------------------------
FIELD_KINDS = ("drive", "closedloop", "telegraph", "ramp", "rest")
TRAIN_SPREAD_SOC0 = (0.12, 0.45)  # the knee is below 20 %; starts low enough to include fresh packs there
TRAIN_MAX_HOURS = 1.0  # light loads start lower (bounds the generation time; the knee is what matters)
FIELD_CASES = 400
RECORDING_S = 120.0  # closed-loop drive recorded for training (the studies use a later stretch)


def training_cases(seed: int, recording: np.ndarray, field_cases: int = FIELD_CASES,
                   grid: list[Profile] | None = None) -> list:
    """The thesis grid on randomized packs plus ``field_cases`` field-like loads (cases.py)."""
    from services.collapse_detector.cases import Spread, draw_cases

    spread = Spread(soc0=TRAIN_SPREAD_SOC0, max_hours=TRAIN_MAX_HOURS)
    grid = thesis_grid() if grid is None else grid
    return (draw_cases(0, seed, (), spread, "train_grid", grid=grid)
            + draw_cases(field_cases, seed + 1, FIELD_KINDS, spread, "train_field", recording=recording))


def _expected_case_steps(c) -> float:
    mean = c.load.level_a / (1.0 if c.kind != "grid" or c.load.profile.shape == "constant" else 2.0)
    return c.soc0 / max(mean, 0.3)


def _randomized_part(cases: list, noise_seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from services.collapse_detector.cases import run_windows
    from services.collapse_detector.features import RobustState

    settings = FeatureSettings(kind="robust")
    ext = FeatureExtractor(settings)
    state = RobustState(len(cases))
    feats, socs, rows_out = [], [], []

    def on_window(rows, wv, wi, soc, _end):
        feats.append(ext(wv, wi, state, rows))
        socs.append(soc)
        rows_out.append(rows)

    run_windows(cases, on_window, noise_seed=noise_seed)
    return np.concatenate(feats), np.concatenate(socs), np.concatenate(rows_out)


def generate_randomized(cases: list, workers: int = 1, noise_seed: int = 0,
                        collapse_soc: float = COLLAPSE_SOC_DEFAULT) -> Dataset:
    """Robust features of every window of ``cases`` (ordered by case, then window), in ``workers`` processes."""
    groups = balanced_groups([_expected_case_steps(c) for c in cases], workers)
    args = [([cases[j] for j in g], noise_seed + k) for k, g in enumerate(groups)]
    if len(groups) == 1:
        parts = [_randomized_part(*args[0])]
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(len(groups), mp_context=mp.get_context("fork")) as pool:
            parts = list(pool.map(_randomized_part, *zip(*args, strict=True)))
    f = np.concatenate([p[0] for p in parts])
    s = np.concatenate([p[1] for p in parts])
    idx = np.concatenate([np.asarray(g, dtype=np.int64)[p[2]] for g, p in zip(groups, parts, strict=True)])
    order = np.argsort(idx, kind="stable")
    return Dataset(f[order], s[order], idx[order], collapse_soc, cases, ROBUST_NAMES)


def robust_dataset(seed: int, field_cases: int = FIELD_CASES, workers: int = 2,
                   collapse_soc: float = COLLAPSE_SOC_DEFAULT) -> tuple[Dataset, str]:
    """The default model's training data: record the closed-loop drive, draw the cases, generate."""
    from services.collapse_detector.loads import record_closed_loop

    cases = training_cases(seed, record_closed_loop(RECORDING_S), field_cases)
    ds = generate_randomized(cases, workers=workers, collapse_soc=collapse_soc)
    return ds, RANDOMIZED_RECIPE.format(field=field_cases, soc0=TRAIN_SPREAD_SOC0, hours=TRAIN_MAX_HOURS, seed=seed)
