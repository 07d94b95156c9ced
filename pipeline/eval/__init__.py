"""Scoring against ground truth: view quality (PSNR, SSIM), poses, depth maps."""
