"""The use cases behind the API: localization from detections (imports geometry, pose, scene)."""
