"""deepvo runtime: the torch-free half of deepvo.

Everything here depends on numpy, scipy, OpenCV, onnxruntime and typer only, so that the
base install runs on an edge box. Training and export import from here, never the reverse.
"""
