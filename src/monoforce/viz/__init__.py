"""Figures (may import any layer; only cli and evaluate import viz)."""
