"""PoseNet: the transform from the real camera to the virtual (mirrored) camera.

A torchvision ResNet18 encoder with a 6-channel first layer reads
``concat(I_real, I_virtual)`` (the photo with water zeroed, and the vertically flipped photo
with the water kept) and a small convolutional head regresses the pose
``T_virtual_real = (R, t)`` (``X_v = R X + t``, DESIGN.md §2) in one of two ways:

* ``free`` (paper, as in Monodepth2): 6 DoF, axis-angle + translation, scaled by
  ``output_scale`` and offset so the untrained net predicts the level mirror at unit
  distance, ``R = I, t = (0, -2, 0)``: depth then starts out in camera-height units and the
  photometric loss has a meaningful gradient from step one. The plane comes from
  :func:`reflectdepth.geometry.plane_from_pose`.
* ``mirror`` (ours): the plane normal as pitch and roll about the level normal ``(0, 1, 0)``,
  ``tanh``-bounded to ``±max_angle_deg``, and the distance fixed to 1 (depth in camera
  heights) or learned (softplus, 1 at initialisation); the pose is
  :func:`reflectdepth.geometry.mirror_pose`, so it is always a true mirror.

ImageNet weights are read from a local torchvision ``resnet18`` state dict when given
(nothing is downloaded); its RGB stem is adapted to 6 channels by :func:`adapt_input_conv`.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchvision.models import resnet18

from reflectdepth import geometry
from reflectdepth.errors import UserError

log = logging.getLogger(__name__)

POSE_HEADS = ("free", "mirror")
DISTANCE_MODES = ("fixed", "learned")
# ImageNet statistics that torchvision's ResNet18 weights expect.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)
# Level mirror at unit distance: t = 2 d F n with n = (0, 1, 0), d = 1.
_LEVEL_T = (0.0, -2.0, 0.0)


def adapt_input_conv(weight: torch.Tensor, in_channels: int) -> torch.Tensor:
    """Adapt a first-layer kernel ``(O, C, k, k)`` to ``in_channels`` input channels.

    The kernel is tiled along the input-channel axis and scaled by ``C / in_channels``, so
    an input made of copies of the original channels gives the original response: for
    RGB → 6 channels, each copy is halved and ``conv6(cat(x, x)) == conv3(x)``
    (the idea of timm's ``adapt_input_conv`` and Monodepth2's multi-image encoder).
    """
    c = weight.shape[1]
    if in_channels == c:
        return weight.clone()
    reps = math.ceil(in_channels / c)
    tiled = weight.repeat(1, reps, 1, 1)[:, :in_channels]
    return tiled * (c / in_channels)


def load_resnet18_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a torchvision ``resnet18`` state dict from a local file (``weights_only=True``).

    Accepts a plain state dict or one under a ``"state_dict"`` key; raises
    :class:`~reflectdepth.errors.UserError` naming the file when it cannot be used.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"pretrained_path: no such file: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's to fix
        raise UserError(
            f"pretrained_path: cannot read {path} as a torch state dict: {exc}"
        ) from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or "conv1.weight" not in state:
        raise UserError(f"pretrained_path: {path} is not a torchvision resnet18 state dict")
    return state


class PoseNet(nn.Module):
    """``(real (B, 3, H, W), virtual (B, 3, H, W)) -> dict(R, t, normal, distance)``.

    Images are in [0, 1] (ImageNet normalisation happens inside). Outputs: ``R`` (B, 3, 3),
    ``t`` (B, 3) with ``X_v = R X + t``; ``normal`` (B, 3) unit, ``distance`` (B,) — the
    water plane ``n·X = d`` in the model's depth units.

    Args:
        head: ``"free"`` or ``"mirror"`` (module docstring).
        output_scale: factor on the raw head outputs. The last layer starts at zero (the
            level unit mirror), so this only sets the learning speed: under SGD a step moves
            the pose by ``∝ lr · output_scale²``. Monodepth2's 0.01 suits Adam; with SGD it
            all but freezes the pose, hence 0.1.
        max_angle_deg: ``mirror`` head: bound on pitch and roll of the normal.
        distance: ``mirror`` head: ``"fixed"`` (d = 1) or ``"learned"`` (softplus).
        pretrained_path: local torchvision ``resnet18`` state dict (ImageNet), or ``None``
            for random initialisation (logged).
    """

    def __init__(
        self,
        head: str = "mirror",
        output_scale: float = 0.1,
        max_angle_deg: float = 30.0,
        distance: str = "fixed",
        pretrained_path: str | None = None,
    ) -> None:
        super().__init__()
        if head not in POSE_HEADS:
            raise ValueError(f"pose head must be one of {', '.join(POSE_HEADS)}; got {head!r}")
        if distance not in DISTANCE_MODES:
            raise ValueError(
                f"distance must be one of {', '.join(DISTANCE_MODES)}; got {distance!r}"
            )
        if not 0.0 < max_angle_deg < 90.0:
            raise ValueError(f"max_angle_deg must be in (0, 90), got {max_angle_deg}")
        # pretrained_path is a build-time input, not part of the architecture: not in config.
        self.config: dict[str, Any] = {
            "head": head,
            "output_scale": output_scale,
            "max_angle_deg": max_angle_deg,
            "distance": distance,
        }
        self.head_type, self.output_scale, self.distance_mode = head, output_scale, distance
        self.max_angle = math.radians(max_angle_deg)

        encoder = resnet18(weights=None)
        encoder.conv1 = nn.Conv2d(6, 64, kernel_size=7, stride=2, padding=3, bias=False)
        encoder.fc = nn.Identity()
        if pretrained_path:
            state = load_resnet18_state_dict(pretrained_path)
            state = {k: v for k, v in state.items() if not k.startswith("fc.")}
            state["conv1.weight"] = adapt_input_conv(state["conv1.weight"], 6)
            try:
                encoder.load_state_dict(state, strict=True)
            except RuntimeError as exc:
                raise UserError(
                    f"pretrained_path: {pretrained_path} does not fit resnet18: {exc}"
                ) from None
            log.info("PoseNet: ImageNet ResNet18 weights loaded from %s", pretrained_path)
        else:
            log.info("PoseNet: no pretrained_path given; ResNet18 encoder randomly initialised")
        self.encoder = nn.Sequential(
            encoder.conv1, encoder.bn1, encoder.relu, encoder.maxpool,
            encoder.layer1, encoder.layer2, encoder.layer3, encoder.layer4,
        )  # fmt: skip
        n_out = 6 if head == "free" else (3 if distance == "learned" else 2)
        self.head = nn.Sequential(
            nn.Conv2d(512, 256, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, n_out, 1),
        )
        # Zero last layer: the untrained net predicts exactly the level unit mirror, whatever
        # the output scale (the gradients of the last layer are non-zero from the start).
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        mean = torch.tensor(_MEAN * 2).view(1, 6, 1, 1)
        std = torch.tensor(_STD * 2).view(1, 6, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        self.register_buffer("level_t", torch.tensor(_LEVEL_T), persistent=False)

    def forward(self, real: torch.Tensor, virtual: torch.Tensor) -> dict[str, torch.Tensor]:
        if real.shape != virtual.shape or real.dim() != 4 or real.shape[1] != 3:
            raise ValueError(
                f"PoseNet expects two (B, 3, H, W) images of one shape, got "
                f"{tuple(real.shape)} and {tuple(virtual.shape)}"
            )
        x = (torch.cat([real, virtual], dim=1) - self.mean) / self.std
        raw = self.head(self.encoder(x)).mean(dim=(2, 3)).float() * self.output_scale
        # The pose maths stays in float32 under mixed precision.
        with torch.autocast(raw.device.type, enabled=False):
            return self._pose(raw)

    def _pose(self, raw: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.head_type == "free":
            R, t = geometry.pose_from_axis_angle(raw[:, :3], raw[:, 3:] + self.level_t)
            normal, distance = geometry.plane_from_pose(R, t)
        else:
            normal = self.normal_from_angles(raw[:, :2])
            if self.distance_mode == "learned":
                # softplus(0 + log(e - 1)) = 1: unit distance at initialisation.
                distance = nn.functional.softplus(raw[:, 2] + math.log(math.e - 1.0))
            else:
                distance = torch.ones_like(raw[:, 0])
            R, t = geometry.mirror_pose(normal, distance)
        return {"R": R, "t": t, "normal": normal, "distance": distance}

    def normal_from_angles(self, raw_angles: torch.Tensor) -> torch.Tensor:
        """Unit plane normal (B, 3) from unbounded ``(pitch, roll)`` outputs (B, 2).

        ``pitch = max_angle * tanh(raw[:, 0])`` (positive: camera looking down, the normal
        tilts forward, +z) and ``roll = max_angle * tanh(raw[:, 1])``, then
        :func:`reflectdepth.geometry.normal_from_pitch_roll`.
        """
        pitch = self.max_angle * torch.tanh(raw_angles[:, 0])
        roll = self.max_angle * torch.tanh(raw_angles[:, 1])
        return geometry.normal_from_pitch_roll(pitch, roll)
