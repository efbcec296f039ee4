"""Estimate the stage's model from raw samples with onnxruntime alone (no cosim needed)."""
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
from scipy import signal

MODEL = Path(__file__).resolve().parents[2] / "models" / "estimator.onnx"  # a checkout's models/ (else: pass a path)
session = ort.InferenceSession(sys.argv[1] if len(sys.argv) > 1 else str(MODEL))
meta = session.get_modelmeta().custom_metadata_map       # L, T, units, targets, doc.* texts
L, T = int(meta["window_length"]), float(meta["sample_time_s"])
t = np.arange(L) * T
v = np.sign(np.sin(2 * np.pi * 7 * t)) + 0.5 * np.sin(2 * np.pi * 31 * t)   # amplifier input, V
plant = signal.lti([148.9, 3.2e5], [1.0, 521.3, 4.5e4])                     # the nominal G0
_, y, _ = signal.lsim(plant, v, t, interp=False)                            # y in um, v held (ZOH)
history = np.stack([y, v], axis=-1)[None].astype(np.float32)   # [1, L, 2]: (y um, v V), newest last
p1, p2, z, k = session.run(["params"], {"history": history})[0][0]
print(f"poles {p1:.1f}, {p2:.1f} rad/s; zero {z:.1f} rad/s; gain k = {k:.1f} um/(V s)")
