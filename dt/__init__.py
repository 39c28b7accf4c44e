"""molDT: offline, return-conditioned molecular design with a Decision Transformer."""

__version__ = "0.1.0"
