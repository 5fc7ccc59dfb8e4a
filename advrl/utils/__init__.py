"""Small shared helpers: devices, run records."""
