"""Reports with figures (matplotlib) about the driving world; app.driving stays numpy-only."""
