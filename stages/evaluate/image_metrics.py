"""Image metrics of renders against held-out views: PSNR, foreground PSNR (PSNR-F), SSIM, LPIPS where installed."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np
import torch
from skimage.metrics import structural_similarity

from stages import logger
from stages.common import InputError

MIN_MSE = 1e-10  # PSNR of identical images is capped at 100 dB (keeps metrics.json finite)

# (pred [H, W, 3], gt [H, W, 3]) in [0, 1] -> distance
ImageDistance = Callable[[np.ndarray, np.ndarray], float]


def psnr_of_mse(mse: float) -> float:
    """PSNR in dB of a mean squared error of [0, 1] images."""
    return float(-10.0 * np.log10(max(mse, MIN_MSE)))


def psnr(pred: np.ndarray, gt: np.ndarray) -> float:
    """PSNR (dB) over every pixel and channel of [H, W, 3] images in [0, 1]."""
    return psnr_of_mse(float(np.mean((pred - gt) ** 2)))


def psnr_foreground(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> Optional[float]:
    """PSNR-F: squared error summed over the mask pixels divided by (mask pixels * 3); None for an empty mask.

    Args:
        pred, gt: [H, W, 3] images in [0, 1].
        mask: [H, W] bool foreground.
    """
    n = int(mask.sum())
    if n == 0:
        return None
    return psnr_of_mse(float(np.sum((pred - gt)[mask] ** 2) / (n * 3)))


def ssim(pred: np.ndarray, gt: np.ndarray) -> float:
    """SSIM of [H, W, 3] images in [0, 1]: Gaussian window (sigma 1.5), as in Wang et al. and the 3DGS evaluation."""
    return float(
        structural_similarity(
            pred, gt, channel_axis=2, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
        )
    )


def lpips_metric(net: str, device: torch.device) -> Optional[ImageDistance]:
    """LPIPS distance when the ``lpips`` package imports and its weights load, else None.

    The package ships its linear heads; torchvision fetches the backbone weights on first use unless cached.
    """
    try:
        import lpips

        model = lpips.LPIPS(net=net, verbose=False).to(device).eval()
    except (ImportError, OSError, RuntimeError) as err:  # not installed, or backbone weights unavailable offline
        logger.info("LPIPS is not computed (%s: %s)", type(err).__name__, err)
        return None

    def distance(pred: np.ndarray, gt: np.ndarray) -> float:
        def tensor(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(x).permute(2, 0, 1)[None].float().to(device) * 2 - 1  # [1, 3, H, W] in [-1, 1]

        with torch.no_grad():
            return float(model(tensor(pred), tensor(gt)).item())

    return distance


def load_render(path: Path, height: int, width: int) -> np.ndarray:
    """[H, W, 3] float32 RGB in [0, 1] of a rendered PNG (an alpha channel is dropped); checks its size."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "unreadable or corrupt image")
    if img.shape[:2] != (height, width):
        raise InputError(path, f"render is {img.shape[1]}x{img.shape[0]}, the view is {width}x{height}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def image_metrics(
    pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray], lpips_fn: Optional[ImageDistance] = None
) -> dict[str, Optional[float]]:
    """PSNR, PSNR-F (None without a mask), SSIM and LPIPS (None without the model) of one view."""
    return {
        "psnr": psnr(pred, gt),
        "psnr_f": None if mask is None else psnr_foreground(pred, gt, mask),
        "ssim": ssim(pred, gt),
        "lpips": None if lpips_fn is None else lpips_fn(pred, gt),
    }
