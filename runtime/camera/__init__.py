"""The camera: intrinsics tied to their resolution, distortion, calibration files and focal self-calibration."""
