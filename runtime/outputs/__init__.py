"""What a run writes: CSV, KITTI, TUM and GeoJSON files, the map, the plots, the flow preview and debug video."""
