"""Perception: locate the named object in the head camera's RGB-D and estimate its 6D pose.

Core (no bus): `services.perception.core.Perception` (`locate`, `pose`, `track`,
`locate_with_backend`), errors `UnknownObject` / `ObjectNotFound`; learned backends in
`backends.py`; the node in `node.py` (`python -m services.perception.node`). Method and
figures: docs/perception.md.
"""
