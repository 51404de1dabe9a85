"""Sub-commands of ``spreader-mj``; each module defines ``register(subparsers)``."""
