"""The standard 5-level U-Net and its two uses: water segmentation and bounded depth.

:class:`UNet` is Ronneberger et al.'s encoder–decoder (double 3×3 conv + BN + ReLU blocks,
2×2 max-pool down, bilinear or transposed-convolution up, skip concatenation) with a
configurable width (channels of level 1, doubling per level: ``w, 2w, 4w, 8w, 16w``). Any
input size works: the input is replicate-padded on the bottom/right to a multiple of 16
and the outputs are cropped back. It can also return coarser decoder outputs
(``num_scales`` > 1) for multi-scale losses.

:class:`SegmentationNet` turns one output channel into a water probability (sigmoid, with
the logits for numerically stable losses); :class:`DepthNet` turns it into a sigmoid
disparity mapped to ``[min_depth, max_depth]`` by :func:`disp_to_depth`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

#: Number of 2× down-samplings of the 5-level U-Net; inputs are padded to ``2**DOWNS``.
DOWNS = 4
UP_MODES = ("bilinear", "transpose")
DEPTH_INPUTS = ("real", "image")


class DoubleConv(nn.Sequential):
    """(3×3 conv → BatchNorm → ReLU) × 2, ``(B, c_in, H, W) -> (B, c_out, H, W)``."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


class Up(nn.Module):
    """Decoder step: up-sample 2× to half the channels, concatenate the skip, DoubleConv.

    ``bilinear`` up-samples then applies a 1×1 conv (``c_in -> c_in/2``); ``transpose`` uses
    a 2×2 stride-2 transposed conv. Both give the same channel counts, so the two variants
    have the same decoder widths.
    """

    def __init__(self, c_in: int, c_out: int, mode: str) -> None:
        super().__init__()
        if mode == "bilinear":
            self.up: nn.Module = nn.Sequential(
                nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                nn.Conv2d(c_in, c_in // 2, 1),
            )
        else:
            self.up = nn.ConvTranspose2d(c_in, c_in // 2, 2, stride=2)
        self.conv = DoubleConv(c_in, c_out)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([skip, self.up(x)], dim=1))


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")


class UNet(nn.Module):
    """5-level U-Net: ``(B, in_channels, H, W) -> list of (B, out_channels, h_s, w_s)``.

    Args:
        in_channels: input channels.
        out_channels: output channels of every head.
        width: channels of level 1 (Ronneberger: 64); level ``k`` has ``width * 2**k``.
        up_mode: ``"bilinear"`` (up-sample + 1×1 conv) or ``"transpose"`` (2×2 transposed conv).
        num_scales: number of outputs, 1..4. Output ``s`` is at scale ``1/2**s``: the full
            resolution ``(H, W)`` for ``s = 0`` and ``(ceil(H/2**s), ceil(W/2**s))`` below it
            (the crop of the padded grid; :func:`upsample_to` maps it back exactly).

    ``forward`` always returns a list (finest first) of raw, unbounded outputs (logits).
    In training mode BatchNorm needs more than one value per channel at the bottleneck,
    i.e. ``B * ceil(H/16) * ceil(W/16) > 1``.
    """

    def __init__(
        self,
        in_channels: int = 3,
        out_channels: int = 1,
        width: int = 64,
        up_mode: str = "bilinear",
        num_scales: int = 1,
    ) -> None:
        super().__init__()
        _check_choice("up_mode", up_mode, UP_MODES)
        if not 1 <= num_scales <= DOWNS:
            raise ValueError(f"num_scales must be in 1..{DOWNS}, got {num_scales}")
        if width < 1 or in_channels < 1 or out_channels < 1:
            raise ValueError("width, in_channels and out_channels must be positive")
        chans = [width * 2**k for k in range(DOWNS + 1)]
        self.num_scales = num_scales
        self.inc = DoubleConv(in_channels, chans[0])
        self.downs = nn.ModuleList(DoubleConv(chans[k], chans[k + 1]) for k in range(DOWNS))
        # ups[0] is the coarsest step (16w -> 8w), ups[-1] the finest (2w -> w).
        self.ups = nn.ModuleList(
            Up(chans[k + 1], chans[k], up_mode) for k in reversed(range(DOWNS))
        )
        # heads[s] reads the decoder output at scale 1/2**s (channels chans[s]).
        self.heads = nn.ModuleList(nn.Conv2d(chans[s], out_channels, 1) for s in range(num_scales))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.dim() != 4:
            raise ValueError(f"UNet expects (B, C, H, W), got shape {tuple(x.shape)}")
        h, w = x.shape[-2:]
        m = 2**DOWNS
        pad_h, pad_w = (-h) % m, (-w) % m
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        feats = [self.inc(x)]
        for down in self.downs:
            feats.append(down(F.max_pool2d(feats[-1], 2)))
        y = feats[-1]
        decoded: dict[int, torch.Tensor] = {}
        for i, up in enumerate(self.ups):
            scale = DOWNS - 1 - i
            y = up(y, feats[scale])
            decoded[scale] = y
        outs = []
        for s, head in enumerate(self.heads):
            hs, ws = -(-h // 2**s), -(-w // 2**s)
            outs.append(head(decoded[s])[..., :hs, :ws])
        return outs


def upsample_to(x: torch.Tensor, scale: int, size: tuple[int, int]) -> torch.Tensor:
    """Up-sample a scale-``s`` U-Net output ``(B, C, h, w)`` to the full ``size = (H, W)``.

    Bilinear with ``align_corners=False`` by the exact factor ``2**scale``, then cropped,
    so coarse pixel ``i`` lands at fine coordinate ``2**s (i + 0.5) - 0.5`` — the grid the
    pooling produced (as Monodepth2 up-samples its coarse disparities before warping).
    """
    if scale == 0:
        return x
    up = F.interpolate(x, scale_factor=2**scale, mode="bilinear", align_corners=False)
    return up[..., : size[0], : size[1]]


def disp_to_depth(
    disp: torch.Tensor, min_depth: float, max_depth: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Map a sigmoid output ``disp`` in [0, 1] to ``(inv_depth, depth)`` in a bounded range.

    ``inv_depth = 1/max_depth + (1/min_depth - 1/max_depth) * disp`` and
    ``depth = 1 / inv_depth``, so ``depth`` lies in ``[min_depth, max_depth]`` (the bounded
    disparity of Monodepth2, written from the equation). Same shape in and out.
    """
    lo, hi = 1.0 / max_depth, 1.0 / min_depth
    inv_depth = lo + (hi - lo) * disp
    return inv_depth, 1.0 / inv_depth


class SegmentationOutput(NamedTuple):
    """``prob``: water probability (B, 1, H, W) in [0, 1]; ``logits``: its pre-sigmoid values."""

    prob: torch.Tensor
    logits: torch.Tensor


class SegmentationNet(nn.Module):
    """Water segmentation: ``image (B, 3, H, W) in [0, 1] -> SegmentationOutput``.

    A 1-output :class:`UNet`; water = 1. ``config`` holds the constructor arguments
    (JSON-serialisable) so the factory can rebuild it from saved weights.
    """

    def __init__(self, width: int = 64, up_mode: str = "bilinear", in_channels: int = 3) -> None:
        super().__init__()
        self.config: dict[str, Any] = {
            "width": width,
            "up_mode": up_mode,
            "in_channels": in_channels,
        }
        self.unet = UNet(in_channels, 1, width=width, up_mode=up_mode)

    def forward(self, image: torch.Tensor) -> SegmentationOutput:
        logits = self.unet(image)[0]
        return SegmentationOutput(torch.sigmoid(logits), logits)


class DepthOutput(NamedTuple):
    """Depth-network outputs, all at the input resolution ``(H, W)``.

    ``depth``: z-depth (B, 1, H, W) in ``[min_depth, max_depth]`` (model units: camera heights
    for the mirror pose with unit distance); ``disp``: the sigmoid output in [0, 1];
    ``depth_scales``: one depth map per scale, finest first (``depth_scales[0] is depth``;
    coarser ones are up-sampled disparities converted to depth, for multi-scale losses);
    ``disp_scales``: the sigmoid outputs at their native resolution ``ceil(H/2**s)``.
    """

    depth: torch.Tensor
    disp: torch.Tensor
    depth_scales: list[torch.Tensor]
    disp_scales: list[torch.Tensor]


class DepthNet(nn.Module):
    """Depth network: ``(image (B, 3, H, W), water_mask (B, 1, H, W)) -> DepthOutput``.

    A 1-output :class:`UNet` whose sigmoid disparity is mapped to
    ``[min_depth, max_depth]`` by :func:`disp_to_depth`. The defaults (0.1 .. 100) are in
    relative units: with the ``mirror`` pose at unit plane distance, or the ``free`` pose
    initialised at the unit-distance level mirror, depth is measured in camera heights.

    Args:
        width, up_mode, num_scales: see :class:`UNet`.
        min_depth, max_depth: output depth range (model units), ``0 < min < max``.
        input_mode: ``"real"`` (paper: the network sees ``I_real``, water pixels zeroed by
            ``water_mask``) or ``"image"`` (the whole photo, reflection included; the mask is
            ignored).
        init_depth: if given, the output biases are set so the untrained network predicts
            about this depth everywhere. The plain sigmoid midpoint is
            ``2 / (1/min + 1/max)`` (≈ 0.2 for 0.1 .. 100): far too near for a reflection
            whose virtual camera sits 2 camera heights below — almost every warped pixel
            would leave the image and the photometric loss would have no gradient.
    """

    def __init__(
        self,
        width: int = 64,
        up_mode: str = "bilinear",
        num_scales: int = 1,
        min_depth: float = 0.1,
        max_depth: float = 100.0,
        input_mode: str = "real",
        init_depth: float | None = None,
    ) -> None:
        super().__init__()
        _check_choice("input_mode", input_mode, DEPTH_INPUTS)
        if not 0.0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        if init_depth is not None and not min_depth < init_depth < max_depth:
            raise ValueError(
                f"init_depth must be inside ({min_depth}, {max_depth}), got {init_depth}"
            )
        self.config: dict[str, Any] = {
            "width": width,
            "up_mode": up_mode,
            "num_scales": num_scales,
            "min_depth": min_depth,
            "max_depth": max_depth,
            "input_mode": input_mode,
            "init_depth": init_depth,
        }
        self.min_depth, self.max_depth, self.input_mode = min_depth, max_depth, input_mode
        self.unet = UNet(3, 1, width=width, up_mode=up_mode, num_scales=num_scales)
        if init_depth is not None:
            lo, hi = 1.0 / max_depth, 1.0 / min_depth
            disp0 = (1.0 / init_depth - lo) / (hi - lo)
            with torch.no_grad():
                for head in self.unet.heads:
                    head.bias.fill_(math.log(disp0 / (1.0 - disp0)))

    def prepare_input(self, image: torch.Tensor, water_mask: torch.Tensor | None) -> torch.Tensor:
        """The network input: ``image * (1 - water_mask)`` for ``"real"``, else ``image``."""
        if self.input_mode == "image":
            return image
        if water_mask is None:
            raise ValueError("DepthNet(input_mode='real') needs the water mask")
        return image * (1.0 - water_mask)

    def forward(self, image: torch.Tensor, water_mask: torch.Tensor | None = None) -> DepthOutput:
        size = (image.shape[-2], image.shape[-1])
        disps = [torch.sigmoid(o) for o in self.unet(self.prepare_input(image, water_mask))]
        depths = [
            disp_to_depth(upsample_to(d, s, size), self.min_depth, self.max_depth)[1]
            for s, d in enumerate(disps)
        ]
        return DepthOutput(depths[0], disps[0], depths, disps)
