"""learn_through experiments."""
