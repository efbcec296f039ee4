"""Track the stage's model block by block with the Kalman estimator file and onnxruntime alone."""
import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
from scipy import signal

MODEL = Path(__file__).resolve().parents[2] / "models" / "estimator_kalman.onnx"  # a checkout's models/ (else: pass a path)
session = ort.InferenceSession(sys.argv[1] if len(sys.argv) > 1 else str(MODEL))
meta = session.get_modelmeta().custom_metadata_map       # B, T, units, initial_state, doc.* texts
B, T, state = int(meta["block_rows"]), float(meta["sample_time_s"]), np.array(json.loads(meta["initial_state"]))
v = np.repeat(np.random.default_rng(0).uniform(-1.0, 2.0, 60), 5 * B)   # random steps, V
plant = signal.lti([1.5 * 148.9, 1.5 * 3.2e5], [1.0, 521.3, 4.5e4])     # G0 with its gain x 1.5
_, y, _ = signal.lsim(plant, v, np.arange(v.size) * T, interp=False)    # y in um, v held (ZOH)
rows = np.stack([y, v], axis=-1).astype(np.float32)     # row k = (y(t_k) um, v(t_k) V), oldest first
for block in rows.reshape(-1, 1, B, 2):                 # one call per block of B rows, [1, B, 2]
    params, state = session.run(None, {"history": block, "state": state})
b1, b0, a1, a0 = params[0]                              # G(s) = (b1 s + b0) / (s^2 + a1 s + a0)
print(f"b1 {b1:.1f} um/(V s), b0 {b0:.4g} um/(V s^2), a1 {a1:.1f} 1/s, a0 {a0:.4g} 1/s^2")
