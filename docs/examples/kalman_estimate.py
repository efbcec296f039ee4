"""Track the stage's model block by block with the Kalman estimator file, onnxruntime and numpy alone."""
import json
import math
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort

MODEL = Path(__file__).resolve().parents[2] / "models" / "estimator_kalman.onnx"  # a checkout's models/ (else: pass a path)
session = ort.InferenceSession(sys.argv[1] if len(sys.argv) > 1 else str(MODEL))
meta = session.get_modelmeta().custom_metadata_map       # B, T, units, initial_state, doc.* texts
B, T, state = int(meta["block_rows"]), float(meta["sample_time_s"]), np.array(json.loads(meta["initial_state"]))
v = np.repeat(np.random.default_rng(0).uniform(-1.0, 2.0, 60), 5 * B)   # random steps, V
# (b1 s + b0) / (s^2 + a1 s + a0) in observer form (x1 = y) with v held: d/dt (x1, x2, v) = M (x1, x2, v);
# one step T of the exact ZOH is expm(M T): 12 Taylor terms of expm(M T / 256), squared 8 times (numpy, no scipy)
m = np.array([[-521.3, 1.0, 1.5 * 148.9], [-4.5e4, 0.0, 1.5 * 3.2e5], [0, 0, 0]]) * T / 2**8   # G0 with its gain x 1.5
zoh = np.linalg.matrix_power(sum(np.linalg.matrix_power(m, n) / math.factorial(n) for n in range(12)), 2**8)  # expm(.. T)
x, y = np.zeros(3), np.empty(v.size)
for i in range(v.size): y[i], x = x[0], zoh @ np.r_[x[:2], v[i]]   # y in um, v held (ZOH)
rows = np.stack([y, v], axis=-1).astype(np.float32)     # row k = (y(t_k) um, v(t_k) V), oldest first
for block in rows.reshape(-1, 1, B, 2):                 # one call per block of B rows, [1, B, 2]
    params, state = session.run(None, {"history": block, "state": state})
b1, b0, a1, a0 = params[0]                              # G(s) = (b1 s + b0) / (s^2 + a1 s + a0)
print(f"b1 {b1:.1f} um/(V s), b0 {b0:.4g} um/(V s^2), a1 {a1:.1f} 1/s, a0 {a0:.4g} 1/s^2")
