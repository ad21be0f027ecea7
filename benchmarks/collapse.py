"""Collapse-detector benchmark (targets below): prints ONE JSON object as the last stdout line.

train_seconds            data generation (thesis grid, 2 processes) + training of the n = 20 thesis
                         model (target ≤ 60 s, with val_mse ≤ 0.045)
val_mse                  its validation-split MSE
inference_ms_per_window  one window through the shipped default model (feature + network), as the
                         service runs it (target ≤ 1 ms)
detect_seconds_per_hour  ``hpr collapse detect``'s work on a one-hour 100 Hz CSV trace: parse + detect
                         (model loaded once; target ≤ 2 s)
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.battery import discharge_batch  # noqa: E402
from services.collapse_detector.data import generate  # noqa: E402
from services.collapse_detector.detect import PackMonitor, detect_trace  # noqa: E402
from services.collapse_detector.features import FeatureSettings  # noqa: E402
from services.collapse_detector.model import load_model  # noqa: E402
from services.collapse_detector.traces import read_csv  # noqa: E402
from services.collapse_detector.train import train  # noqa: E402


def main() -> None:
    settings = FeatureSettings(kind="thesis")
    t0 = time.perf_counter()
    ds = generate(settings=settings, workers=2)
    gen_s = time.perf_counter() - t0
    res = train(ds, settings, hidden=20, optimizer="adam", seed=0)
    train_s = time.perf_counter() - t0

    det = load_model()
    mon = PackMonitor(det)
    rng = np.random.default_rng(0)
    v = 23.0 + 0.01 * rng.standard_normal(200 * 500)
    windows = 0
    t1 = time.perf_counter()
    for k in range(len(v)):
        if mon.add(v[k], 2.0, 0.01) is not None:
            windows += 1
    per_window_ms = (time.perf_counter() - t1) / windows * 1e3  # includes the 199 sample appends

    n = 360_000  # one hour at 100 Hz
    cur = 2.0 + 1.5 * (np.arange(n) // 1000 % 2)
    volts = discharge_batch(cur[None, :], 0.01, soc0=0.3).voltages[0]
    cur = cur[: len(volts)]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "hour.csv"
        t = np.arange(len(volts)) * 0.01
        np.savetxt(path, np.column_stack([t, volts, cur]), delimiter=",", header="t,voltage,current", comments="",
                   fmt=["%.2f", "%.5f", "%.4f"])
        t2 = time.perf_counter()
        tt, vv, ii = read_csv(path)
        detect_trace(det, tt, vv, ii)
        detect_s = (time.perf_counter() - t2) * 3600.0 / (len(volts) * 0.01)

    print(json.dumps({
        "train_seconds": round(train_s, 2),
        "generation_seconds": round(gen_s, 2),
        "val_mse": round(res.metrics["val_mse"], 5),
        "test_accuracy": round(res.metrics["test_accuracy"], 4),
        "windows": int(len(ds.soc)),
        "inference_ms_per_window": round(per_window_ms, 4),
        "detect_seconds_per_hour": round(detect_s, 3),
    }))


if __name__ == "__main__":
    main()
