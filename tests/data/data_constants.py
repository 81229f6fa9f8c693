"""Sizes of the session's synthetic dataset (shared by conftest.py and the tests)."""

LENGTHS = (24, 32, 40)
IMAGE_SIZE = 64
FPS = 10
