"""Geometry of free-form patch objects: the object itself, its generator and tessellation."""
