"""View quality as the 3DGS papers measure it.

PSNR and SSIM from scikit-image, SSIM with the 11x11 Gaussian window of sigma 1.5 of Wang
et al. (as the 3DGS evaluation code uses), on RGB in [0, 1].
"""

from __future__ import annotations

import numpy as np


def score(rendered: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """PSNR (dB; inf for identical images) and SSIM of two (H, W, 3) float images in [0, 1]."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    psnr = np.inf if np.array_equal(rendered, truth) else peak_signal_noise_ratio(truth, rendered, data_range=1.0)
    ssim = structural_similarity(
        truth, rendered, channel_axis=2, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    return float(psnr), float(ssim)
