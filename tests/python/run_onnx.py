"""Runs an ONNX model in Python's onnxruntime on raw float32 inputs; writes raw float32 outputs.

usage: run_onnx.py MODEL OUT_DIR NAME=SHAPE:FILE [NAME=SHAPE:FILE ...]
SHAPE is dims joined by 'x' (e.g. 1x14). Outputs are written as OUT_DIR/<output name>.f32.
Used by the Rust parity tests, so that every exported model is checked in both runtimes.
"""
import os
import sys

import numpy as np
import onnxruntime as ort


def main(argv):
    model, out_dir, specs = argv[1], argv[2], argv[3:]
    feeds = {}
    for spec in specs:
        name, rest = spec.split("=", 1)
        shape, path = rest.split(":", 1)
        dims = [int(d) for d in shape.split("x")]
        feeds[name] = np.fromfile(path, dtype="<f4").reshape(dims)
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    outputs = session.run(None, feeds)
    for meta, value in zip(session.get_outputs(), outputs):
        np.asarray(value, dtype="<f4").tofile(os.path.join(out_dir, meta.name + ".f32"))
    print("onnxruntime", ort.__version__, "ran", model)


if __name__ == "__main__":
    main(sys.argv)
