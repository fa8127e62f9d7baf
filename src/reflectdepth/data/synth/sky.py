"""Sky and distant landscape: radiance for rays that leave the scene (depth 0, invalid).

The sky is a function of direction only: a zenith-to-horizon gradient, a sun disc with a glow
(sunny scenes), clouds on a flat layer high above (fractal noise with a coverage threshold,
lit tops and darker bases; a dense grey deck when overcast), and a band of distant hills or
mountains above the horizon whose height varies with azimuth (hazy, several ridges). Being
at infinity, the distant band mirrors exactly in calm water; its GT depth is 0 like the sky's
(it lies beyond the 120 m of valid depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reflectdepth.data.synth import noise


@dataclass
class Sky:
    """Parameters of one scene's sky (linear RGB radiance, arbitrary but shared units).

    Attributes:
        zenith, horizon: sky colours straight up and at the horizon.
        sun_dir: (3,) unit vector towards the sun, heading frame (y down).
        sun_color: sun disc radiance colour (0 for overcast).
        glow: strength of the forward-scattering glow around the sun.
        cloud_cover: fraction of the sky under clouds (0..1).
        cloud_color, cloud_shade: lit and shaded cloud colours.
        cloud_scale: cloud feature size in metres on the layer at ``cloud_height``.
        cloud_offset: (2,) offset of the cloud pattern (varies per scene).
        ridges: list of (base elevation rad, amplitude rad, azimuth frequency, phase, colour)
            for the distant hill bands, farthest first.
        haze: colour distant objects fade to.
    """

    zenith: np.ndarray
    horizon: np.ndarray
    sun_dir: np.ndarray
    sun_color: np.ndarray
    glow: float
    cloud_cover: float
    cloud_color: np.ndarray
    cloud_shade: np.ndarray
    cloud_scale: float
    cloud_offset: np.ndarray
    ridges: list
    haze: np.ndarray
    cloud_height: float = 1500.0

    def radiance(self, D: np.ndarray, footprint: float) -> np.ndarray:
        """Radiance ``(3, N)`` float32 of unit directions ``D`` (3, N); ``footprint`` is the
        angular pixel size (rad), used to prefilter clouds."""
        n = D.shape[1]
        up = -D[1]
        elev = np.arcsin(np.clip(up, -1, 1))
        # gradient: horizon colour in a thin band, zenith colour above
        g = np.clip(up, 0, 1) ** 0.45
        col = self.horizon[:, None] * (1 - g) + self.zenith[:, None] * g
        cos_sun = np.clip(D.T @ self.sun_dir, -1, 1).astype(np.float32)
        if self.glow > 0:
            glow = self.glow * (np.exp((cos_sun - 1) * 12.0) * 0.6 + np.exp((cos_sun - 1) * 300.0))
            col = col + glow[None, :] * self.sun_color[:, None] * 0.25
        # clouds on a layer: coordinates where the ray meets it, faded near the horizon
        hit = up > 0.015
        if self.cloud_cover > 0 and hit.any():
            i = np.nonzero(hit)[0]
            s = self.cloud_height / up[i]
            cx = (D[0, i] * s) / self.cloud_scale + self.cloud_offset[0]
            cz = (D[2, i] * s) / self.cloud_scale + self.cloud_offset[1]
            fp = footprint * s / (up[i] * self.cloud_scale)
            f = noise.fbm(cx, cz, octaves=5, gain=0.5, footprint=fp, fields=2)
            level = np.interp(self.cloud_cover, [0, 0.5, 1], [2.2, 0.0, -2.0])
            dens = np.clip((f[:, 0] - level) * 0.6, 0, 1) ** 0.8
            dens = dens * np.clip(up[i] * 8.0, 0, 1)  # thin out towards the horizon haze
            shade = np.clip(0.5 + 0.35 * f[:, 1] - 0.3 * dens, 0, 1)
            ccol = self.cloud_shade[:, None] * (1 - shade) + self.cloud_color[:, None] * shade
            if self.glow > 0:
                ccol = (
                    ccol
                    + (np.exp((cos_sun[i] - 1) * 8.0) * 0.5)[None, :]
                    * self.sun_color[:, None]
                    * 0.15
                )
            col[:, i] = col[:, i] * (1 - dens) + ccol * dens
        if self.glow > 0:
            disc = np.clip((cos_sun - np.cos(0.0095)) / 2e-5, 0, 1)
            col = col + disc[None, :] * self.sun_color[:, None] * 40.0
        # distant ridges (farthest first, each nearer one covers it)
        az = np.arctan2(D[0], D[2])
        for base, amp, freq, phase, colour in self.ridges:
            prof = noise.fbm(
                az * freq + phase, np.full(n, phase * 0.37, np.float32), octaves=4, fields=1
            )
            top = base + amp * (0.55 + 0.45 * prof[:, 0])
            land = elev < top
            if land.any():
                shade = 0.9 + 0.1 * np.clip((top[land] - elev[land]) / max(amp, 1e-3), 0, 1)
                col[:, land] = colour[:, None] * shade[None, :]
        return col.astype(np.float32)
