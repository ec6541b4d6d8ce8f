"""Torch-side exporters (extra ``export``). The only place in the project that imports torch."""
