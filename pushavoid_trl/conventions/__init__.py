"""Conventions shared by the world, perception, the Gaussian map and the shield (camera model and spec,
semantic class ids, gripper geometry). A base package: it imports nothing else of pushavoid_trl."""
