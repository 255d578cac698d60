"""sls experiments."""
