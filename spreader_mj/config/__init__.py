"""Parameters and the input files they name: the lowest layer; it imports nothing of the package above it."""
