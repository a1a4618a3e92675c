"""Poses and trajectories: SE(3) and Euler YXZ math, the row record, KITTI/TUM files and geodesy."""
