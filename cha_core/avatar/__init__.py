"""Avatar data: inner body, skeleton and garments in the canonical pose, and their file format."""
from cha_core.avatar.model import Avatar, GarmentData, MeshData, load_avatar, save_avatar

__all__ = ["Avatar", "GarmentData", "MeshData", "load_avatar", "save_avatar"]
