"""The neural backend's representation: a dense voxel grid of density and colour in O.

A :class:`GridField` holds two parameter grids over an axis-aligned box ``[lo, hi]`` of the
object frame O: a raw density ``(1, 1, Nx, Ny, Nz)`` and a raw colour ``(1, 3, Nx, Ny, Nz)``
(separate tensors, so each has its own learning rate). Points are looked up by trilinear
interpolation (``torch.nn.functional.grid_sample``), all of them in one call, so a batch of
rays costs one gather.

- Density: ``sigma = softplus(raw)`` in units of ``unit_m`` (the final voxel edge), i.e. a
  sample of length ``l`` (m) has opacity ``1 - exp(-sigma * l / unit_m)``. That keeps the
  learning rates and the mesh level independent of the object's size and unchanged when
  the grid is refined.
- Colour: ``sigmoid(raw)``, view-independent RGB in [0, 1] (the scans are lit diffusely;
  the texture stage bakes the final colours from the images anyway).
- The grid starts as a uniform fog (``init_density`` per voxel, as a NeRF field starts):
  nothing but the loss removes it, which is what the ablation's variant (i) shows.
- SDF mode (``sdf_beta`` set, VolSDF's density on a grid): the raw grid is a signed distance
  ``s`` in final voxels (positive outside) and ``sigma = Psi_beta(-s) / beta`` with ``Psi_beta``
  the CDF of a zero-mean Laplace distribution of scale ``beta`` voxels: ``1 / beta`` inside, 0
  outside, ``0.5 / beta`` on ``s = 0``. A field of this form cannot hold a thin fog spread over
  the object's depth: it has a surface from the first step. It starts as the ellipsoid inscribed
  in the box (NeuS/VolSDF start from a sphere); the eikonal term (:meth:`GridField.regularisers`)
  keeps ``s`` a distance, so the density steps up over ~``beta`` everywhere on the surface.

Coarse to fine: :meth:`GridField.upsample` resamples the parameters to a finer grid
(the optimiser is rebuilt by the caller). Units: metres.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from numpy.typing import NDArray


def inverse_softplus(y: float) -> float:
    """``x`` with ``softplus(x) = y`` (y > 0)."""
    return float(y + math.log(-math.expm1(-y)))


class GridField(torch.nn.Module):
    """Dense density + RGB grid over ``[lo, hi]`` (m, in O); see the module docstring."""

    lo: torch.Tensor
    """Box corner (3,) in O (m), a buffer."""
    hi: torch.Tensor
    """Opposite corner (3,) in O (m), a buffer."""

    def __init__(
        self,
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        shape: tuple[int, int, int],
        unit_m: float,
        init_density: float = 0.03,
        device: str | torch.device = "cpu",
        sdf_beta: float | None = None,
    ) -> None:
        super().__init__()
        self.register_buffer("lo", torch.as_tensor(np.asarray(lo), dtype=torch.float32, device=device))
        self.register_buffer("hi", torch.as_tensor(np.asarray(hi), dtype=torch.float32, device=device))
        self.unit_m = float(unit_m)
        self.sdf_beta = sdf_beta
        """None: density mode (``softplus(raw)``); else the Laplace scale (voxels) of SDF mode."""
        if sdf_beta is None:
            raw = torch.full(
                (1, 1, *shape), inverse_softplus(init_density), dtype=torch.float32, device=device
            )
        else:
            raw = self._ellipsoid_sdf(shape).to(device)[None, None]
        self.density_raw = torch.nn.Parameter(raw)
        self.colour_raw = torch.nn.Parameter(torch.zeros((1, 3, *shape), dtype=torch.float32, device=device))
        self.carved: torch.Tensor | None = None
        """(Nx, Ny, Nz) bool: the grid points :meth:`carve` last emptied (known free space, the
        gripper's own volume), or None. :meth:`regularisers` leaves out every difference that
        touches one."""

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid points along x, y, z."""
        s = self.density_raw.shape[2:]
        return (int(s[0]), int(s[1]), int(s[2]))

    def _ellipsoid_sdf(self, shape: tuple[int, int, int]) -> torch.Tensor:
        """Approximate signed distance (final voxels, positive outside) of the ellipsoid inscribed
        in the box, at the grid points of a ``shape`` grid: ``(|q| - 1) * min(radii)`` with ``q`` the
        point in the ellipsoid's unit coordinates (exact on the shortest axis; the eikonal term
        straightens the rest)."""
        lo, hi = self.lo.cpu().double(), self.hi.cpu().double()
        axes = [
            torch.linspace(float(lo[i]), float(hi[i]), n, dtype=torch.float64) for i, n in enumerate(shape)
        ]
        p = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
        r = (hi - lo) / 2
        q = ((p - (lo + hi) / 2) / r).norm(dim=-1)
        return ((q - 1.0) * float(r.min()) / self.unit_m).float()

    def activate(self, raw: torch.Tensor) -> torch.Tensor:
        """Density per voxel from raw grid values (density or SDF mode, see the module docstring)."""
        if self.sdf_beta is None:
            return F.softplus(raw)
        b = self.sdf_beta
        e = 0.5 * torch.exp(-raw.abs() / b)
        return torch.where(raw > 0, e, 1.0 - e) / b

    @property
    def spacing(self) -> float:
        """Current grid spacing (m), the largest of the three axes."""
        n = torch.tensor(self.shape, dtype=torch.float32, device=self.lo.device) - 1
        return float(((self.hi - self.lo) / n).max())

    def _normalise(self, p: torch.Tensor) -> torch.Tensor:
        """Points (N, 3) in O -> grid_sample coordinates (1, N, 1, 1, 3), order (z, y, x)."""
        x = (p - self.lo) / (self.hi - self.lo) * 2.0 - 1.0
        return x.flip(-1).reshape(1, -1, 1, 1, 3)

    def query_density(self, p: torch.Tensor) -> torch.Tensor:
        """Density per voxel (N,) at points (N, 3) in O."""
        v = F.grid_sample(self.density_raw, self._normalise(p), mode="bilinear", align_corners=True)
        return self.activate(v.reshape(-1))

    def query_colour(self, p: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] (N, 3) at points (N, 3) in O."""
        v = F.grid_sample(self.colour_raw, self._normalise(p), mode="bilinear", align_corners=True)
        return torch.sigmoid(v.reshape(3, -1).T)

    def query(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density per voxel (N,) and RGB (N, 3) at points (N, 3) in O."""
        return self.query_density(p), self.query_colour(p)

    def density(self) -> torch.Tensor:
        """Density per voxel at the grid points, (Nx, Ny, Nz)."""
        return self.activate(self.density_raw[0, 0])

    @torch.no_grad()
    def carve(self, mask: torch.Tensor) -> None:
        """Empty the grid points of the boolean (Nx, Ny, Nz) ``mask`` (known free space); the
        smoothness terms of :meth:`regularisers` then skip them (see there)."""
        self.carved = mask
        raw = self.density_raw[0, 0]
        if self.sdf_beta is None:
            raw[mask] = -10.0
        else:  # outside, at least ``20 beta``: density below 1e-9 / beta
            raw[mask] = raw[mask].clamp(min=20.0 * self.sdf_beta)

    def regularisers(
        self, n: int = 0, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(density term, colour term)`` over a random box of about ``n`` grid points (0: the whole
        grid, which costs a pass over it). Colour: the total variation, the mean squared difference of
        the raw colour to its +x, +y, +z neighbours. Density mode: the same total variation of the raw
        density; SDF mode: the eikonal term ``(|grad s| - 1)^2`` (forward differences, ``s`` per
        final voxel), which keeps ``s`` a distance (a total variation would flatten it into a fog).
        The box (a contiguous crop, its sides in the grid's proportions, at a random place) is an
        unbiased sample of the grid's terms like random points, but its gradient is a slice, not
        a scatter into the whole grid, so it costs a fraction of a step.

        A difference between a grid point :meth:`carve` emptied and its neighbour is left out (the
        mean still over all differences): the carved space is known empty, which says nothing of
        the space beside it, and an object touching the gripper is dense right up to its face.
        Smoothed across that face, the emptied volume drained the density of everything next to it
        that no ray holds (on the scripted soup can without depth: the patches under the fingers,
        6-8 mm deep)."""
        sx, sy, sz = self.shape
        cells = (sx - 1) * (sy - 1) * (sz - 1)
        f = 1.0 if n <= 0 or n >= cells else (n / cells) ** (1.0 / 3.0)
        side = [max(1, min(s - 1, round((s - 1) * f))) for s in self.shape]
        dev = self.density_raw.device
        start = [
            int(torch.randint(s - 1 - c + 1, (), device=dev, generator=generator))
            for s, c in zip(self.shape, side, strict=True)
        ]
        box = tuple(slice(o, o + c + 1) for o, c in zip(start, side, strict=True))
        d = self.density_raw[0, 0][box]
        c = self.colour_raw[0][(slice(None), *box)]

        def diffs(g: torch.Tensor) -> list[torch.Tensor]:
            """Forward differences along the last three axes at the crop's inner points."""
            base = g[..., :-1, :-1, :-1]
            return [
                g[..., 1:, :-1, :-1] - base,
                g[..., :-1, 1:, :-1] - base,
                g[..., :-1, :-1, 1:] - base,
            ]

        keep: list[torch.Tensor] | None = None
        if self.carved is not None and self.carved.shape == self.shape:
            free = (~self.carved[box]).to(d.dtype)
            base = free[:-1, :-1, :-1]
            keep = [base * free[1:, :-1, :-1], base * free[:-1, 1:, :-1], base * free[:-1, :-1, 1:]]

        def tv(g: list[torch.Tensor]) -> torch.Tensor:
            """Sum over the axes of the mean squared difference, the kept ones only."""
            if keep is None:
                return torch.stack([(x**2).mean() for x in g]).sum()
            return torch.stack([(x**2 * k).mean() for x, k in zip(g, keep, strict=True)]).sum()

        colour = tv(diffs(c))
        dd = diffs(d)
        if self.sdf_beta is None:
            return tv(dd), colour
        step = self.spacing / self.unit_m  # grid spacing in final voxels
        grad = torch.stack(dd, -1) / step
        eik = (grad.norm(dim=-1) - 1.0) ** 2
        if keep is not None:
            eik = eik * keep[0] * keep[1] * keep[2]
        return eik.mean(), colour

    @torch.no_grad()
    def upsample(self, shape: tuple[int, int, int]) -> None:
        """Resample the parameters onto a ``shape`` grid over the same box (trilinear)."""
        for name in ("density_raw", "colour_raw"):
            g = F.interpolate(getattr(self, name).data, size=shape, mode="trilinear", align_corners=True)
            setattr(self, name, torch.nn.Parameter(g.contiguous()))

    @torch.no_grad()
    def occupancy(self, min_density: float) -> torch.Tensor:
        """Boolean (Nx, Ny, Nz) grid: some density above ``min_density`` within one cell
        (max-pooled, so trilinear lookups next to an occupied point are kept)."""
        d = self.density()[None, None]
        return (F.max_pool3d(d, 3, stride=1, padding=1)[0, 0] > min_density).contiguous()

    def occupied_at(self, occ: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Nearest-point lookup of ``occ`` at points (N, 3); False outside the box."""
        n = torch.tensor(self.shape, device=p.device)
        ijk = torch.round((p - self.lo) / (self.hi - self.lo) * (n - 1)).long()
        inside = ((ijk >= 0) & (ijk < n)).all(-1)
        ijk = torch.minimum(ijk.clamp(min=0), n - 1)
        flat = (ijk[:, 0] * self.shape[1] + ijk[:, 1]) * self.shape[2] + ijk[:, 2]
        return inside & occ.reshape(-1)[flat]  # one flat gather, not three index tensors

    @torch.no_grad()
    def grid_points(self) -> torch.Tensor:
        """Grid point positions (Nx, Ny, Nz, 3) in O."""
        axes = [
            torch.linspace(float(self.lo[i]), float(self.hi[i]), s, device=self.lo.device)
            for i, s in enumerate(self.shape)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


def grid_shape(extent: NDArray[np.float64], resolution: int) -> tuple[int, int, int]:
    """Grid points per axis for a box of ``extent`` (m) with ``resolution`` along the longest side
    (cubic voxels)."""
    vox = float(extent.max()) / (resolution - 1)
    s = np.maximum(np.ceil(extent / vox).astype(int) + 1, 4)
    return (int(s[0]), int(s[1]), int(s[2]))
