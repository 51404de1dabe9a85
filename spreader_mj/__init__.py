"""spreader-mj: an open, fast and honest simulator of centrifugal fertilizer spreaders.

Data flows one way: ``params`` → ``model`` → stepping/feeding → ``events`` →
``metrics`` / images / recordings.
"""

__version__ = "0.1.0"
