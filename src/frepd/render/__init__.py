"""Rendering: exact ray casting of deformed free-form patches, a mesh path, images and video."""
