"""Motion: the essential matrix, the road-plane scale, and the strategies (head, hybrid) that make each pair's step."""
