#!/usr/bin/env python3
"""Run an exported roughtorch estimator with onnxruntime and numpy only (no torch needed).

    python onnx/run_onnx.py estimator.onnx inputs.npz outputs.npz

``inputs.npz`` holds ``specular`` and ``diffuse`` ``(B, P, C, H, W)`` and ``view`` ``(B, 3, H, W)``
(float32); ``outputs.npz`` receives one array per output map.
"""
from __future__ import annotations

import sys

import numpy as np
import onnxruntime as ort


def run(model_path: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    sess = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"])
    feed = {i.name: np.ascontiguousarray(inputs[i.name], dtype=np.float32) for i in sess.get_inputs()}
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, feed)))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    with np.load(argv[1]) as data:
        out = run(argv[0], {k: data[k] for k in data.files})
    np.savez(argv[2], **out)
    print(f"wrote {argv[2]}: {', '.join(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
