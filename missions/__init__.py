"""The missions and the paper's experiments, installed as the package `spider_missions` (package data read
with importlib.resources), so the commands find them wherever the package is installed."""
