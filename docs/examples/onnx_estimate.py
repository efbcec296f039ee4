"""Estimate the stage's model from raw samples with onnxruntime and numpy alone (no cosim, no scipy)."""
import math
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort

MODEL = Path(__file__).resolve().parents[2] / "models" / "estimator.onnx"  # a checkout's models/ (else: pass a path)
session = ort.InferenceSession(sys.argv[1] if len(sys.argv) > 1 else str(MODEL))
meta = session.get_modelmeta().custom_metadata_map       # L, T, units, targets, doc.* texts
L, T = int(meta["window_length"]), float(meta["sample_time_s"])
t = np.arange(L) * T
v = np.sign(np.sin(2 * np.pi * 7 * t)) + 0.5 * np.sin(2 * np.pi * 31 * t)   # amplifier input, V
# (b1 s + b0) / (s^2 + a1 s + a0) in observer form (x1 = y) with v held: d/dt (x1, x2, v) = M (x1, x2, v);
# one step T of the exact ZOH is expm(M T): 12 Taylor terms of expm(M T / 256), squared 8 times (numpy, no scipy)
m = np.array([[-521.3, 1.0, 148.9], [-4.5e4, 0.0, 3.2e5], [0, 0, 0]]) * T / 2**8   # M T / 256 of G0
zoh = np.linalg.matrix_power(sum(np.linalg.matrix_power(m, n) / math.factorial(n) for n in range(12)), 2**8)  # expm(.. T)
x, y = np.zeros(3), np.empty(L)
for i in range(L): y[i], x = x[0], zoh @ np.r_[x[:2], v[i]]   # y in um, v held (ZOH)
history = np.stack([y, v], axis=-1)[None].astype(np.float32)   # [1, L, 2]: (y um, v V), newest last
p1, p2, z, k = session.run(["params"], {"history": history})[0][0]
print(f"poles {p1:.1f}, {p2:.1f} rad/s; zero {z:.1f} rad/s; gain k = {k:.1f} um/(V s)")
