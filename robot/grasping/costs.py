"""Grasp costs and filters of the thesis (eq. 4.1 - 4.16). Lower cost is better.

Every function is vectorised over M candidates and returns an (M,) array (pair costs: (n, n)).
The per-candidate point sums come from :class:`ClosingStats`, which
:mod:`robot.grasping.candidates` fills in one pass over candidates x points.

Frame convention: the thesis writes the finger direction as G_y (Drake's WSG frame); in our
gripper frame G (robot/gripper.py) fingers run along G_x, the closing axis is G_y. So the
"component of the normal along the closing axis" n_Gy is ``n . G_y`` here as well, and the
axis-alignment cost (4.3) aligns the approach axis G_x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import cdist

FloatArray = NDArray[np.float64]


@dataclass
class ClosingStats:
    """Sums over the closing region C of each candidate, with n_i = n_Gy of point i (unitless)."""

    n_points: int
    """|P|: points in the object cloud."""
    n_closing: NDArray[np.int64]
    """|C| per candidate (M,)."""
    sum_ny2: FloatArray
    """sum over C of n_i^2 (M,)."""
    sum_exp_ny2: FloatArray
    """sum over C of exp(n_i^2) (M,)."""
    n_good: NDArray[np.int64]
    """|G| (4.11): points of C with |n_i| > tau_normals (M,)."""

    def subset(self, index: ArrayLike) -> ClosingStats:
        """Stats of a subset of candidates (mask or indices)."""
        i = np.asarray(index)
        return ClosingStats(
            self.n_points, self.n_closing[i], self.sum_ny2[i], self.sum_exp_ny2[i], self.n_good[i]
        )


def antipodal_cost(stats: ClosingStats) -> FloatArray:
    """(4.1) antipodal_cost = - sum_{p_i in C} (n_Gy^i)^2."""
    return -stats.sum_ny2


def antipodal_cost_weighted(stats: ClosingStats, w_antipodal: float) -> FloatArray:
    """(4.2) -w_antipodal / |P| * sum_{p_i in C} exp((n_Gy^i)^2)."""
    return -w_antipodal * stats.sum_exp_ny2 / max(stats.n_points, 1)


def antipodal_cost_hybrid(
    stats: ClosingStats, w_antipodal: float, w_all: float, w_closing: float
) -> FloatArray:
    """(4.8) -w_antipodal (w_all / |P| + w_closing / |C|) * sum_{p_i in C} exp((n_Gy^i)^2).

    Candidates with an empty closing region get 0 for the |C| term.
    """
    s = stats.sum_exp_ny2
    per_closing = np.divide(s, stats.n_closing, out=np.zeros_like(s), where=stats.n_closing > 0)
    return -w_antipodal * (w_all * s / max(stats.n_points, 1) + w_closing * per_closing)


def axis_alignment_cost(axes: ArrayLike, a_desired: ArrayLike, w_alignment: float) -> FloatArray:
    """(4.3) -w_alignment |G_axis . a_desired| for (M, 3) unit gripper axes and a unit (3,) axis.

    Method 1 passes G_x (our finger direction; the thesis' G_y, see module note).
    """
    a = np.asarray(a_desired, dtype=np.float64)
    return -w_alignment * np.abs(np.asarray(axes, dtype=np.float64) @ (a / np.linalg.norm(a)))


def split_ratios(points: ArrayLike, cloud_points: ArrayLike, axes: ArrayLike) -> FloatArray:
    """(4.4) split_ratio_i = 1 - |2 (p_i - c_i) / (max_i - min_i)| of (M, 3) points, per axis.

    Coordinates are taken along the rows of ``axes`` (3, 3) (the cloud's principal axes);
    max/min/centre c_i over the (P, 3) cloud. 1 = centre of the bounding box, 0 = an edge.
    Returns (M, 3), column i for axis i.
    """
    A = np.asarray(axes, dtype=np.float64)
    c = np.asarray(cloud_points, dtype=np.float64) @ A.T
    lo, hi = c.min(axis=0), c.max(axis=0)
    centre = (hi + lo) / 2.0
    span = np.maximum(hi - lo, 1e-12)
    return 1.0 - np.abs(2.0 * (np.asarray(points, dtype=np.float64) @ A.T - centre) / span)


def split_ratio_cost_axis_aligned(ratios: FloatArray, a: int, w_split_ratio: float) -> FloatArray:
    """(4.5) -w_split_ratio * sum_{i != a} split_ratio_i, for (M, 3) ratios and aligned axis index a."""
    keep = [i for i in range(ratios.shape[1]) if i != a]
    return -w_split_ratio * ratios[:, keep].sum(axis=1)


def split_ratio_cost(ratios: FloatArray, w_split_ratio: float) -> FloatArray:
    """(4.7) -w_split_ratio * (sum of the two LARGEST of the three split ratios).

    The thesis' formula reads "(1), (2) smallest" but its text says the two largest (the lowest
    is uninformative because grasp origins lie on the surface); we follow the text.
    """
    s = np.sort(ratios, axis=1)
    return -w_split_ratio * (s[:, -1] + s[:, -2])


def sequential_grasp_cost(alignment: FloatArray, split: FloatArray, antipodal: FloatArray) -> FloatArray:
    """(4.6) axis_alignment_cost + split_ratio_cost_axis_aligned + antipodal_cost_weighted."""
    return alignment + split + antipodal


def individual_grasp_cost(split: FloatArray, antipodal_hybrid: FloatArray) -> FloatArray:
    """(4.9) split_ratio_cost (4.7) + antipodal_cost_hybrid (4.8)."""
    return split + antipodal_hybrid


def enclosed_fraction(stats: ClosingStats) -> FloatArray:
    """|C| / |P|, left side of (4.10)."""
    return stats.n_closing / max(stats.n_points, 1)


def aligned_fractions(stats: ClosingStats) -> tuple[FloatArray, FloatArray]:
    """(|G| / |P|, |G| / |C|): left sides of (4.12) and (4.13) (0 where C is empty)."""
    g = stats.n_good.astype(np.float64)
    per_closing = np.divide(g, stats.n_closing, out=np.zeros_like(g), where=stats.n_closing > 0)
    return g / max(stats.n_points, 1), per_closing


def stable_grasp_mask(
    stats: ClosingStats, tau_enclosed: float, tau_all_aligned: float, tau_closing_aligned: float
) -> NDArray[np.bool_]:
    """Method 2 conditions (4.10), (4.12), (4.13); |G| already uses tau_normals (4.11)."""
    all_aligned, closing_aligned = aligned_fractions(stats)
    return (
        (enclosed_fraction(stats) >= tau_enclosed)
        & (all_aligned >= tau_all_aligned)
        & (closing_aligned >= tau_closing_aligned)
    )


def translation_cost_matrix(
    origins: ArrayLike, cloud_points: ArrayLike, w_translation: float = 1.0
) -> FloatArray:
    """(4.14) translation_cost_ij = -exp(||p_i - p_j|| / ||p_max - p_min||), (n, n), symmetric.

    p_i are the grasps' origin points; p_max, p_min the coordinate-wise max and min of the cloud.
    ``w_translation`` (1 in the thesis) scales the term.
    """
    p = np.asarray(origins, dtype=np.float64)
    cloud = np.asarray(cloud_points, dtype=np.float64)
    scale = max(float(np.linalg.norm(cloud.max(axis=0) - cloud.min(axis=0))), 1e-12)
    out = cdist(p, p)
    out *= 1.0 / scale
    np.exp(out, out=out)
    out *= -w_translation
    return out


def rotation_cost_matrix(x_axes: ArrayLike, w_rotation: float) -> FloatArray:
    """(4.15) w_rotation (exp(|clip(x_i . x_j, -1, 1)|) - 1) / (e - 1), (n, n), symmetric, in [0, w]."""
    x = np.asarray(x_axes, dtype=np.float64)
    c = x @ np.ascontiguousarray(x.T)  # a contiguous right operand: ~20x faster BLAS path
    np.abs(c, out=c)
    np.minimum(c, 1.0, out=c)
    np.exp(c, out=c)
    c -= 1.0
    c *= w_rotation / (np.e - 1.0)
    return c


def pair_cost_matrix(individual: ArrayLike, translation: FloatArray, rotation: FloatArray) -> FloatArray:
    """(4.16) pair_cost_ij = individual_i + individual_j + translation_ij + rotation_ij, (n, n).

    All n(n-1) ordered pairs in one pass; the diagonal (a grasp paired with itself) is +inf.
    """
    c = np.asarray(individual, dtype=np.float64)
    total = translation + rotation
    total += c[:, None]
    total += c[None, :]
    np.fill_diagonal(total, np.inf)
    return total


def vertical_alignment_cost(x_axes: ArrayLike, w_vertical: float) -> FloatArray:
    """Bin picking (4.5.1), first alignment: -w_vertical (G_x . (-z_W)), signed (a grasp from
    below scores worse than a side grasp). A (4.3)-style term on the approach axis."""
    return w_vertical * np.asarray(x_axes, dtype=np.float64)[:, 2]
