"""Trajectory metrics (KITTI devkit, ATE, RPE) and the baselines vo-eval scores against."""
