"""Motion geometry: the essential matrix, the road-plane scale and the estimators that turn flow into a step."""
