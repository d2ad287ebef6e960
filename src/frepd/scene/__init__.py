"""Scenes: TOML files describing objects, how they are held and pushed and what they hit
(docs/scenes.md), validated with pydantic, and simulated frame by frame by :class:`SceneSim`."""

from frepd.scene.loader import bundled_scenes, load_scene
from frepd.scene.schema import Scene
from frepd.scene.sim import SceneSim, StepFailed


def scene_schema() -> dict:
    """The JSON Schema of scene files."""
    return Scene.model_json_schema()


__all__ = ["Scene", "SceneSim", "StepFailed", "bundled_scenes", "load_scene", "scene_schema"]
