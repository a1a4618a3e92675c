"""The exported model: its contract and manifest, ONNX sessions, the DIS flow and frame preprocessing."""
