"""Datasets: the built-in synthetic endoscopy renderer and loaders for the real formats."""
