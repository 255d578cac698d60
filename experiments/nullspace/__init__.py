"""nullspace experiments."""
