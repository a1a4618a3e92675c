"""Synthetic KITTI-format drives: route, textures, city, ray-cast renderer, exact flow, dataset writer."""
