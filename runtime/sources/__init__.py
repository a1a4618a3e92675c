"""Where frames come from: video files, cameras, network streams, image folders, globs and KITTI sequences."""
