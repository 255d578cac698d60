"""pushing experiments."""
