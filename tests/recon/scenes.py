"""Helpers of the recon tests' synthetic ray-cast scenes."""

from __future__ import annotations

import numpy as np


def look_at(eye: np.ndarray) -> np.ndarray:
    """X_OC of a camera at ``eye`` (in O, m) looking at O's origin, O's z up in the image."""
    z = -eye / np.linalg.norm(eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    X = np.eye(4)
    X[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    X[:3, 3] = eye
    return X
