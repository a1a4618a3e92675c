"""Pure numpy/OpenCV foundations: errors, config, geometry, pose files, geodesy, preprocessing, the model contract."""
