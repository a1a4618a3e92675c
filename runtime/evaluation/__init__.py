"""Trajectory metrics (KITTI devkit, ATE, RPE), baselines and plots, for vo-eval and the benches."""
