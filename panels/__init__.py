"""Panel classes: draw state, never compute."""
from . import main

CLASSES = main.CLASSES
