"""Motion primitives, the task-sequence runner and built-in jobs."""
