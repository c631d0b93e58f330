"""Mixed-Density Diffuser: diffusion planning with per-position temporal jumps K_i."""

__version__ = "0.1.0"
