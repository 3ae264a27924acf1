"""How well can any method place a soft shadow edge on the simulated texture?

The band/far criterion asks the matte to be right to a small fraction of a pixel. Inside the
penumbra the scene under the shadow is unknown, so the edge is located only through what the
texture's statistics allow: its continuity across the edge (the mean) and its contrast,
dimmed by the shadow (the spread). This prints the Cramer-Rao bound on the position of one
straight edge of a given length for the simulator's scene (`textured_scene`: equal-contrast
octaves of 1..32 px, 300 DN at 2000 DN; `add_sensor_noise`; transmission 0.35, offset
40 DN), from the exact Gaussian model of the observation:

    observed = lit * (1 - m (1 - t)) + m o + noise,   lit ~ N(2000, K_texture)

(Fisher information of the mean and of the covariance, texture and shot noise, Fourier
along the edge, exact across it), and what a shift of the true matte by that much does to
the band/far ratio (`boundary_error_ratio` on `shadowed_scene`, seed 0): the band/far
ratio to expect from an unbiased estimate whose error is the bound (the ratio's square
grows with the shift's). A fit of several lines (rotation too, corners) does worse.

    .venv/bin/python bench/bench_shadow_bound.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.special import ndtr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitk_ops.shadow import apply_correction  # noqa: E402
from mitk_ops.simulate_shadow import (  # noqa: E402
    boundary_error_ratio,
    penumbra_sigma,
    shadowed_scene,
)

OCTAVES_PX = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def _texture_psd(fx: np.ndarray, fy: float, texture_dn: float) -> np.ndarray:
    """2-D power spectral density (DN^2 px^2) of `textured_scene`'s texture at (fx, fy)
    cycles/px: each octave is white noise blurred by a Gaussian of its scale, normalised to
    the same variance."""
    f2 = fx**2 + fy**2
    per_octave = texture_dn**2 / len(OCTAVES_PX)
    return sum(per_octave * 4 * np.pi * s * s * np.exp(-4 * np.pi**2 * s * s * f2)
               for s in OCTAVES_PX)


def edge_information(sigma_px: float, *, texture_dn: float = 300.0, lit_dn: float = 2000.0,
                     transmission: float = 0.35, offset_dn: float = 40.0,
                     electrons_per_dn: float = 30.0, read_noise_dn: float = 0.8,
                     across_px: int = 160, n_fy: int = 96, n_fx: int = 2048):
    """Fisher information on an edge's shift per px of its length, ``(mean part, spread
    part)`` in 1/px^2 per px: ``1 / sqrt(I * length)`` is the bound on the shift (px)."""
    x = np.arange(across_px) - across_px / 2 + 0.5
    depth = 1.0 - transmission
    matte = ndtr(-x / sigma_px)  # shadow on the negative side
    d_matte = np.exp(-0.5 * (x / sigma_px) ** 2) / (np.sqrt(2 * np.pi) * sigma_px)
    light = 1.0 - matte * depth
    d_light = -depth * d_matte
    d_mean = (offset_dn - lit_dn * depth) * d_matte
    noise = (lit_dn * light + matte * offset_dn) / electrons_per_dn + read_noise_dn**2 + 1 / 12
    d_noise = d_mean / electrons_per_dn  # shot noise follows the mean
    fx = (np.arange(n_fx) + 0.5) / n_fx - 0.5
    lags = np.arange(-across_px + 1, across_px)
    lag_index = np.rint(x[:, None] - x[None, :]).astype(int) + across_px - 1
    cos = np.cos(2 * np.pi * fx[None, :] * lags[:, None])

    def covariance(fy: float) -> np.ndarray:
        # the texture's cross-spectral density along the edge at frequency fy, exact across
        per_lag = (_texture_psd(fx, fy, texture_dn)[None, :] * cos).sum(axis=1) / n_fx
        return per_lag[lag_index]

    info_spread = 0.0
    for fy in (np.arange(n_fy) + 0.5) / n_fy - 0.5:
        k = covariance(fy)
        s = light[:, None] * k * light[None, :] + np.diag(noise)
        ds = (d_light[:, None] * k * light[None, :] + light[:, None] * k * d_light[None, :]
              + np.diag(d_noise))
        a = np.linalg.solve(s, ds)
        info_spread += 0.5 * float(np.sum(a * a.T)) / n_fy
    k0 = covariance(0.0)
    s0 = light[:, None] * k0 * light[None, :] + np.diag(noise)
    info_mean = float(d_mean @ np.linalg.solve(s0, d_mean))
    return info_mean, info_spread


def ratio_of_shifted_truth(scene, penumbra_px: float, shift_px: float) -> float:
    """Band/far ratio of `scene`'s (`shadowed_scene`) true matte moved `shift_px` outward
    (first order), with the true correction: what an edge placed that far off costs."""
    matte = scene.matte.astype(np.float64)
    gy, gx = np.gradient(matte)
    moved = np.clip(matte + shift_px * np.hypot(gx, gy), 0, 1).astype(np.float32)
    gain = 1 / 0.35
    corrected = apply_correction(scene.observed, moved, gain, -40.0 * gain)
    return boundary_error_ratio(scene.matte, scene.lit, corrected, penumbra_px)


def main() -> int:
    lengths = (150, 300, 600)
    print("Cramer-Rao bound on one straight shadow edge's position, simulated MI texture")
    for penumbra_px in (3.0, 8.0, 15.0):
        info_mean, info_spread = edge_information(penumbra_sigma(penumbra_px))
        bounds = [1 / np.sqrt((info_mean + info_spread) * n) for n in lengths]
        scene = shadowed_scene((512, 512), penumbra_px, seed=0)
        ratios = [ratio_of_shifted_truth(scene, penumbra_px, b) for b in bounds]
        cells = ", ".join(f"{n} px: {b:.3f} px -> {r:.2f}"
                          for n, b, r in zip(lengths, bounds, ratios, strict=True))
        print(f"  penumbra {penumbra_px:4.1f} px: information per px of edge {info_mean:.4f} "
              f"(mean) + {info_spread:.4f} (spread); bound and band/far ratio of the truth "
              f"moved that much, edge of {cells}; truth itself "
              f"{ratio_of_shifted_truth(scene, penumbra_px, 0.0):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
