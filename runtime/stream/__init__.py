"""The path a frame takes in vo-run: source -> session (flow and head) -> pipeline -> writers."""
