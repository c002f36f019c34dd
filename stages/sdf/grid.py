"""Dense voxel grids over a bounding box: geometry, trilinear sampling (values + central-difference gradients),
resampling, touched-voxel sets, stencil regularisers and whole-grid smoothing.

A grid stores one value row per grid *point*; point (i, j, k) sits at ``origin + (i, j, k) * voxel_size`` and its
flat index is ``i * Y * Z + j * Z + k``. Tables are ``[V, D]`` (V = X * Y * Z points, D channels).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
import torch
import torch.nn.functional as F

# Corner offsets of a cell ({0, 1}^3) and the same corners shifted by -e_a / +e_a (central differences).
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # [8, 3]
_SHIFTS = torch.tensor([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])  # [7, 3]


@dataclass(frozen=True)
class GridGeometry:
    """Where a dense grid lives: origin (grid point 0), voxel size and number of points per axis."""

    origin: tuple[float, float, float]  # world position of grid point (0, 0, 0)
    voxel_size: float  # spacing of the grid points
    shape: tuple[int, int, int]  # points per axis (X, Y, Z)

    @classmethod
    def from_bbox(cls, bbox: np.ndarray, resolution: int) -> "GridGeometry":
        """Grid of about ``resolution^3`` points covering ``bbox`` [2, 3] (min, max), centred on it."""
        bbox = np.asarray(bbox, dtype=np.float64)
        extent = np.maximum(bbox[1] - bbox[0], 1e-6)
        voxel = float(np.cbrt(np.prod(extent) / resolution**3))
        shape = np.maximum(np.ceil(extent / voxel).astype(int) + 1, 2 * MARGIN + 4)
        centre = bbox.mean(0)
        origin = centre - (shape - 1) * voxel / 2
        return cls(tuple(float(x) for x in origin), voxel, tuple(int(s) for s in shape))

    @property
    def n_points(self) -> int:
        return int(np.prod(self.shape))

    @property
    def bbox(self) -> np.ndarray:
        """[2, 3] (min, max) of the grid points."""
        o = np.array(self.origin)
        return np.stack([o, o + (np.array(self.shape) - 1) * self.voxel_size])

    @property
    def strides(self) -> tuple[int, int, int]:
        return (self.shape[1] * self.shape[2], self.shape[2], 1)

    def points(self, device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """World positions of all grid points, [X, Y, Z, 3]."""
        axes = [
            torch.arange(n, device=device, dtype=dtype) * self.voxel_size + o for n, o in zip(self.shape, self.origin)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)

    def flat_offsets(self, offsets: torch.Tensor) -> torch.Tensor:
        """Flat index offsets of integer offsets [..., 3]."""
        s = torch.tensor(self.strides, device=offsets.device)
        return (offsets * s).sum(-1)

    def to_dict(self) -> dict:
        return {"origin": list(self.origin), "voxel_size": self.voxel_size, "shape": list(self.shape)}


@dataclass
class CellLookup:
    """Cells of a batch of points: base point index, fractional position and trilinear corner weights."""

    base: torch.Tensor  # [N] flat index of the cell's (0, 0, 0) corner
    frac: torch.Tensor  # [N, 3] position inside the cell in [0, 1]
    weights: torch.Tensor  # [N, 8] trilinear weights of the corners in _CORNERS order

    def __getitem__(self, sel: torch.Tensor) -> "CellLookup":
        return CellLookup(self.base[sel], self.frac[sel], self.weights[sel])


# Samples keep MARGIN grid points to the border: room for the central-difference stencil (1) and for the
# bi-Laplacian regulariser (2) around every cell corner they read.
MARGIN = 2


def margin_box(geom: GridGeometry) -> np.ndarray:
    """[2, 3] region where samples may lie (the grid bbox shrunk by MARGIN voxels)."""
    return geom.bbox + np.array([[1.0], [-1.0]]) * MARGIN * geom.voxel_size


def lookup(geom: GridGeometry, points: torch.Tensor) -> CellLookup:
    """Cells of points [N, 3] inside :func:`margin_box` (others are clamped to the last cells inside it)."""
    g = (points - points.new_tensor(geom.origin)) / geom.voxel_size
    hi = torch.tensor(geom.shape, device=points.device) - 2 - MARGIN
    cell = g.floor().long().clamp(min=MARGIN)
    cell = torch.minimum(cell, hi)
    frac = g - cell.to(g.dtype)  # [N, 3]
    base = (cell * torch.tensor(geom.strides, device=points.device)).sum(-1)  # [N]
    wx, wy, wz = (torch.stack([1 - frac[:, a], frac[:, a]], -1) for a in range(3))  # [N, 2] each
    w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)  # [N, 8]
    return CellLookup(base, frac, w)


def stencil_indices(geom: GridGeometry, cells: CellLookup, with_gradient: bool) -> torch.Tensor:
    """Flat indices of the points a sample reads: [N, 8] corners, or [N, 56] (corners shifted by 0, +-e_a)."""
    shifts = _SHIFTS if with_gradient else _SHIFTS[:1]
    off = geom.flat_offsets((shifts[:, None, :] + _CORNERS[None]).reshape(-1, 3).to(cells.base.device))
    return cells.base[:, None] + off[None]


def gather(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of ``table`` [V(, D)] at indices [N, K] -> [N, K(, D)] (index_select: faster than advanced indexing)."""
    return table.index_select(0, idx.reshape(-1)).view(*idx.shape, *table.shape[1:])


def interpolate_sdf(
    values: torch.Tensor, weights: torch.Tensor, voxel_size: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Trilinear SDF and its central-difference gradient from the 56 stencil values.

    Args:
        values: [N, 56] SDF at the points of :func:`stencil_indices` (``with_gradient=True``).
        weights: [N, 8] trilinear corner weights.
        voxel_size: grid spacing.

    Returns:
        sdf [N] and gradient [N, 3]. The gradient is (f(p + h e_a) - f(p - h e_a)) / 2h, i.e. the trilinear
        interpolation of the central-difference gradient grid (smooth across cells, unlike the analytic one).
    """
    f = (values.view(-1, 7, 8) * weights[:, None, :]).sum(-1)  # [N, 7]
    grad = (f[:, 1::2] - f[:, 2::2]) / (2 * voxel_size)
    return f[:, 0], grad


def interpolate_sdf_analytic(
    values: torch.Tensor, cells: CellLookup, voxel_size: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Trilinear SDF and its analytic (per-cell) gradient from the 8 corner values [N, 8] (cheap, for culling)."""
    sdf = (values * cells.weights).sum(-1)
    v = values.view(-1, 2, 2, 2)
    t = cells.frac
    lerp = lambda a, b, s: a + (b - a) * s  # noqa: E731
    dx = v[:, 1] - v[:, 0]  # [N, 2, 2] over (y, z)
    dy = v[:, :, 1] - v[:, :, 0]  # [N, 2, 2] over (x, z)
    dz = v[:, :, :, 1] - v[:, :, :, 0]  # [N, 2, 2] over (x, y)
    bil = lambda d, s, r: lerp(lerp(d[:, 0, 0], d[:, 0, 1], r), lerp(d[:, 1, 0], d[:, 1, 1], r), s)  # noqa: E731
    grad = torch.stack([bil(dx, t[:, 1], t[:, 2]), bil(dy, t[:, 0], t[:, 2]), bil(dz, t[:, 0], t[:, 1])], -1)
    return sdf, grad / voxel_size


def interpolate_rows(rows: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of multi-channel corner rows [N, 8, D] with weights [N, 8] -> [N, D]."""
    return (rows * weights[..., None]).sum(1)


def sample_volume(volume: torch.Tensor, geom: GridGeometry, points: torch.Tensor) -> torch.Tensor:
    """Trilinear sampling of a dense volume [X, Y, Z] or [X, Y, Z, D] at points [N, 3] (border-clamped).

    Returns [N] or [N, D]. Used for resampling (upsampling, mesh grids, hull transfer), not in the hot path.
    """
    vol = volume if volume.dim() == 4 else volume[..., None]
    vol = vol.permute(3, 0, 1, 2)[None]  # [1, D, X, Y, Z]
    scale = points.new_tensor([(n - 1) * geom.voxel_size for n in geom.shape])
    norm = (points - points.new_tensor(geom.origin)) / scale * 2 - 1  # [N, 3] in [-1, 1]
    grid = norm.flip(-1).view(1, -1, 1, 1, 3).to(vol.dtype)  # grid_sample wants (z, y, x) for [X, Y, Z] volumes
    out = F.grid_sample(vol, grid, mode="bilinear", padding_mode="border", align_corners=True)
    out = out.view(vol.shape[1], -1).T  # [N, D]
    return out[:, 0] if volume.dim() == 3 else out


def resample(volume: torch.Tensor, src: GridGeometry, dst: GridGeometry, chunk: int = 1 << 22) -> torch.Tensor:
    """Trilinear resampling of a volume [X, Y, Z(, D)] from grid ``src`` onto the points of grid ``dst``."""
    pts = dst.points(volume.device, volume.dtype).view(-1, 3)
    out = torch.cat([sample_volume(volume, src, p) for p in pts.split(chunk)])
    return out.view(*dst.shape, *volume.shape[3:])


def sphere_sdf(geom: GridGeometry, centre: np.ndarray, radius: float, device=None) -> torch.Tensor:
    """Exact signed distance to a sphere (negative inside) at the grid points, [X, Y, Z]."""
    pts = geom.points(device)
    return (pts - pts.new_tensor(np.asarray(centre, dtype=np.float32))).norm(dim=-1) - radius


class TouchedSet:
    """Unique grid points read by a batch of samples, without sorting: a reusable mark buffer of size V."""

    def __init__(self, n_points: int, device: torch.device):
        self.mark = torch.zeros(n_points, dtype=torch.bool, device=device)
        self.remap = torch.zeros(n_points, dtype=torch.long, device=device)

    def __call__(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Unique indices [U] (sorted) of ``idx`` [N, K] and the local index [N, K] of every entry into them."""
        self.mark.index_fill_(0, idx.reshape(-1), True)
        touched = self.mark.nonzero().squeeze(1)
        self.mark[touched] = False
        self.remap[touched] = torch.arange(len(touched), device=idx.device)
        return touched, self.remap[idx]


# The 25-point stencil of the bi-Laplacian L L (L: 7-point Laplacian): centre 42, faces -12, 2 x faces 1, edges 2.
_FACES = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
_EDGES = [tuple(a if k == i else b if k == j else 0 for k in range(3))
          for i in range(3) for j in range(i + 1, 3) for a in (-1, 1) for b in (-1, 1)]  # fmt: skip
_BILAP_OFFSETS = torch.tensor([(0, 0, 0)] + _FACES + [tuple(2 * x for x in f) for f in _FACES] + _EDGES)  # [25, 3]
_BILAP_COEFS = torch.tensor([42.0] + [-12.0] * 6 + [1.0] * 6 + [2.0] * 12)  # [25]


def tv_gradient(
    table: torch.Tensor, geom: GridGeometry, idx: torch.Tensor, w_tv: float, w_grad_tv: float
) -> tuple[torch.Tensor, float]:
    """Gradient of the total-variation regularisers at points [U], Voxurf's ``total_variation_add_grad`` style.

    ``E = (w_tv * sum_edges |v_i - v_j|^2 + w_grad_tv * sum_a sum_edges |D_a v_i - D_a v_j|^2) / U`` has the
    gradient ``2 (-w_tv L v + w_grad_tv L L v) / U`` (L: 7-point Laplacian, L L its 25-point square; neighbours
    read from the full table). The normalisation by the number U of regularised points keeps the balance with the
    photometric gradient (a mean over rays, spread over about U points) independent of resolution and batch size.

    Args:
        table: [V, D] grid values.
        geom: grid geometry.
        idx: [U] points to regularise (the cell corners read by the batch), at least MARGIN from the border.
        w_tv: weight of the first-order term.
        w_grad_tv: weight of the second-order term (TV of the gradient).

    Returns:
        gradient [U, D] and the mean over the points of sum_j |v_j - v_i|^2 / 2 (for logging).
    """
    off = geom.flat_offsets(_BILAP_OFFSETS.to(idx.device))  # [25]
    vals = table[idx[:, None] + off[None, :7]]  # [U, 7, D]: centre and the 6 neighbours
    diff = vals[:, 1:] - vals[:, :1]
    grad = -w_tv * diff.sum(1)
    if w_grad_tv:
        coef = _BILAP_COEFS.to(idx.device, table.dtype)
        far = table[idx[:, None] + off[None, 7:]]  # [U, 18, D]
        grad = grad + w_grad_tv * ((vals * coef[:7, None]).sum(1) + (far * coef[7:, None]).sum(1))
    return grad * (2 / max(len(idx), 1)), float((diff**2).sum(1).mean() / 2) if len(idx) else 0.0


def gaussian_kernel(sigma: float, device: torch.device | None = None) -> torch.Tensor:
    """Normalised 1D Gaussian taps [2r + 1] with radius r = ceil(2 sigma) (sigma in voxels)."""
    r = max(1, int(np.ceil(2 * sigma)))
    x = torch.arange(-r, r + 1, device=device, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur_dense(table: torch.Tensor, geom: GridGeometry, kernel: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of a whole single-channel table [V, 1] with ``kernel`` [K] (border values repeated)."""
    k, r = kernel.to(table.dtype), len(kernel) // 2
    vol = table.view(1, 1, *geom.shape)
    for axis in range(3):
        view = [1, 1, 1, 1, 1]
        view[2 + axis] = len(k)
        pad = [0, 0, 0, 0, 0, 0]
        pad[2 * (2 - axis)] = pad[2 * (2 - axis) + 1] = r  # F.pad counts from the last axis
        vol = F.conv3d(F.pad(vol, pad, mode="replicate"), k.view(view))
    return vol.reshape(-1, 1)


def thin_plate_fairing(volume: np.ndarray, tau: float) -> np.ndarray:
    """``volume`` [X, Y, Z] after a time ``tau`` (voxels^4) of the thin-plate flow ``v_t = -laplacian^2 v``.

    Solved exactly in the cosine basis (DCT-II), where the discrete Laplacian is diagonal with eigenvalues
    ``sum_axis 2 (1 - cos(pi k / n))``: each mode is damped by ``exp(-tau eigenvalue^2)``. The volume is first
    extended by odd reflection (linear extrapolation) far enough that the cosine basis's even reflection at the
    extended border moves the original one by under 0.02 voxels. A linear field is kept, and so is the distance to a
    sphere (biharmonic off its centre), which a Gaussian blur moves inwards by about sigma^2 / R; undulations a few
    voxels across are damped far more than by a blur that keeps the same coarse shapes.
    """
    pad = int(np.ceil(6 * tau**0.25))
    ext = np.pad(volume.astype(np.float64), pad, mode="reflect", reflect_type="odd")
    eig = np.zeros(ext.shape)
    for axis, n in enumerate(ext.shape):
        shape = [1, 1, 1]
        shape[axis] = n
        eig = eig + (2 * (1 - np.cos(np.pi * np.arange(n) / n))).reshape(shape)
    coeffs = scipy.fft.dctn(ext, type=2, norm="ortho", workers=-1)
    out = scipy.fft.idctn(coeffs * np.exp(-tau * eig**2), type=2, norm="ortho", workers=-1)
    return out[pad:-pad, pad:-pad, pad:-pad]


def smooth_sparse(
    geom: GridGeometry, rows: torch.Tensor, values: torch.Tensor, kernel: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Separable Gaussian blur of a sparse single-channel field given at points ``rows`` [U] (values [U, 1]).

    Scattered into a dense box around the rows (their bounds plus the kernel radius, clipped to the grid), blurred
    with ``kernel`` [K] along each axis (zero outside the grid), and returned as the nonzero points [U'] (sorted)
    and their values [U', 1]. Blurring an SDF gradient this way equals back-propagating through a Gaussian-smoothed
    grid (Voxurf's smoothed SDF, see :func:`blur_dense` and ``smooth_render``), or, when the unblurred grid is the
    rendered one, a smoothed descent direction.
    """
    if len(rows) == 0:
        return rows, values
    k, r = kernel.to(values.dtype), len(kernel) // 2
    shape = torch.tensor(geom.shape, device=rows.device)
    ijk = torch.stack([rows // geom.strides[0], rows // geom.strides[1] % geom.shape[1], rows % geom.shape[2]], -1)
    lo = (ijk.amin(0) - r).clamp(min=0)
    hi = torch.minimum(ijk.amax(0) + r + 1, shape)
    box = [int(x) for x in hi - lo]
    local = ijk - lo
    flat = (local[:, 0] * box[1] + local[:, 1]) * box[2] + local[:, 2]
    dense = values.new_zeros(box[0] * box[1] * box[2]).index_add_(0, flat, values[:, 0]).view(1, 1, *box)
    for axis in range(3):
        view = [1, 1, 1, 1, 1]
        view[2 + axis] = len(k)
        pad = [0, 0, 0, 0, 0, 0]
        pad[2 * (2 - axis)] = pad[2 * (2 - axis) + 1] = r  # F.pad counts from the last axis
        dense = F.conv3d(F.pad(dense, pad), k.view(view))
    nz = dense[0, 0].nonzero()  # [U', 3] sorted (row-major), hence sorted flat indices
    out_rows = ((nz + lo) * torch.tensor(geom.strides, device=rows.device)).sum(-1)
    return out_rows, dense[0, 0][nz[:, 0], nz[:, 1], nz[:, 2]][:, None]
