"""Operator classes: thin wrappers that validate input and call appfusion_addon."""
from . import check, paint, stage

CLASSES = check.CLASSES + stage.CLASSES + paint.CLASSES
