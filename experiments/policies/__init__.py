"""policies experiments."""
