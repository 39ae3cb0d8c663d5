"""Inference-side helpers: preprocessing for the ONNX models (imports geometry, cv2)."""
