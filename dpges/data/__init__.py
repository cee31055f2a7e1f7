"""Cameras, dataset readers (NeRF-Synthetic, COLMAP) and image loading.

``from dpges.data import Camera, load_dataset`` is the usual entry point; ``dpges.data.sfm``
(structure from motion with pycolmap) and ``dpges.data.synth`` (synthetic scenes) are imported
on their own because they pull in heavier dependencies.
"""

from .camera import Camera
from .dataset import DatasetError, SceneData, View, detect_layout, load_dataset, scene_extent

__all__ = ["Camera", "DatasetError", "SceneData", "View", "detect_layout", "load_dataset", "scene_extent"]
