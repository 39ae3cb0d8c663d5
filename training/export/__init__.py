"""torch → ONNX export with metadata, and its parity check."""
