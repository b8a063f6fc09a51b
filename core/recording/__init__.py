"""The AppFusion recording format v1: writer, reader and strict validator."""
