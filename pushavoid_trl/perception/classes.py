"""Re-export: the class ids live in :mod:`pushavoid_trl.conventions.classes` (kept for old imports)."""
from pushavoid_trl.conventions.classes import BACKGROUND, FLEXIBLE, FRUIT, NAMES, NUM_CLASSES, RIGID  # noqa: F401
