"""deepvo export: a checkpoint -> an ONNX model folder the runtime loads, and its parity check (needs the `export` extra)."""
