"""ik experiments."""
