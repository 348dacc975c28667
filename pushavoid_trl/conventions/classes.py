"""Semantic classes of the map, in channel order (background, fruit, flexible, rigid)."""
BACKGROUND = 0
FRUIT = 1
FLEXIBLE = 2
RIGID = 3
NUM_CLASSES = 4
NAMES = ("background", "fruit", "flexible", "rigid")
