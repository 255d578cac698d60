"""alspg experiments."""
