"""Reproducing the paper's study: render, build a map, localize, and measure LIDIA against FIF.

Needs the evaluation extras (OpenCV, SciPy, matplotlib); the rest of the core does not import this package.
"""
