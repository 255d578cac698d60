"""impedance experiments."""
