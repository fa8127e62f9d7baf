"""Inference: one photo → water mask, plane, plane-completed depth and point cloud.

The :class:`Predictor` holds the three trained networks (segmentation, depth, pose) and runs
the paper's inference pipeline (Algorithm 1 without the loss) at a fixed *network size*:

1. the image is resized to the network size (bilinear, antialiased, as in training) and ``K``
   with it (:func:`reflectdepth.geometry.scale_intrinsics`);
2. the segmentation net gives the water probability (threshold 0.5) — or the user's mask;
3. the depth net predicts the depth of ``I_real`` (with ``tta="flip"``, the default of a
   bundle, averaged with its un-flipped depth of the left-right flipped photo); the pose net
   reads ``(I_real, I_flip)`` and gives the mirror pose and the water plane ``n·X = d``;
4. the network depth is resized bilinearly to the INPUT resolution (as in the paper's
   evaluation), and water pixels get the depth of the plane computed at the input resolution
   with the input ``K`` (:func:`reflectdepth.geometry.plane_depth`), clipped to the depth
   net's ``max_depth``.

Units: depth and ``d`` share one scale. With the ``mirror`` pose head and its distance fixed
to 1 the model's unit is the camera height; a known camera height ``h`` (metres) turns the
result into metres with ``scale = h / d``. :class:`Prediction` says which unit it holds.

Optional test-time refinement (``refine_steps``) fine-tunes copies of the depth and pose nets
on the input image itself with the training loss (:class:`DepthObjective
<reflectdepth.training.objective.DepthObjective>`, without Lightning; Adam for depth, SGD for
pose).

The steps around this core flow (input checks, the reflection's plane, stereo, level, fusion
and refinement) are in :mod:`reflectdepth.predict_steps`; the options' values and defaults in
:mod:`reflectdepth.predict_options`.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from reflectdepth import geometry, predict_options, predict_steps
from reflectdepth.errors import UserError
from reflectdepth.predict_options import (
    AUTO_PRECISION,
    DEFAULT_THRESHOLD,
    FUSE_SOURCES,
    LEVEL_SOURCES,
    MASK_FILLS,
    NO_DEFAULT_MODEL,
    PLANE_SOURCES,
    PRECISIONS,
    REFINE_OBJECTIVES,
    RUNTIMES,
    SHORELINE_MODES,
    TTA_MODES,
    bundle_defaults,
    check_threshold,
    one_of,
    resolve_device,
    resolve_precision,
)
from reflectdepth.prediction import Prediction

PathLike = str | os.PathLike


def default_weights_path() -> Path:
    """The shipped default model (``reflectdepth/weights/default.safetensors``)."""
    return predict_options.default_weights_path()


class Predictor:
    """Image → :class:`Prediction` with the three networks (see the module docstring).

    Build it with :meth:`from_weights`. The caller picks the device; the networks stay in
    eval mode and run under ``torch.inference_mode()``.

    Args:
        networks: ``{"depth": DepthNet, "pose": PoseNet, "segmentation": SegmentationNet}``;
            without a segmentation net every call needs a user mask.
        network_size: ``(W, H)`` the networks run at; ``None`` = each input's own size.
        threshold: water probability at and above which a pixel is water.
        config: the weights' JSON config (its ``train_config`` gives the refinement loss).
        source: where the weights came from (recorded in outputs).
        device: torch device.
        runtime: ``"torch"`` or ``"onnx"`` (the networks exported in memory and run by
            onnxruntime, :mod:`reflectdepth.runtime`; refinement still uses torch).
        precision: ``"fp32"``, ``"bf16"`` (autocast; CPUs with native bf16, recent GPUs),
            ``"fp16"`` (CUDA autocast) for the network forwards, or ``"auto"``
            (:func:`resolve_precision`); geometry stays float32. ``self.precision`` is the
            resolved value.
        channels_last: run the networks in the channels-last memory format.
        compile: ``torch.compile`` the networks (inductor with freezing; the first call of
            each input size compiles, seconds to minutes).
        plane: where the water plane's normal comes from: ``"network"`` (the pose net, the
            paper) or ``"reflection"`` (:mod:`reflectdepth.reflection_plane`: the epipole of
            the photo and its reflection, from SIFT matches; the pose net's normal where
            fewer than 4 matches agree, or where the estimate fails
            :func:`~reflectdepth.reflection_plane.check_plane_normal`: a horizon rolled
            beyond 10°, water above its horizon, or too far from the pose net's normal —
            recorded in :attr:`Prediction.plane_checks`). The pose net's normal, when used,
            is checked too (roll, horizon) and flagged, not replaced. The distance (the
            scale) is the pose net's either way; a ``plane_normal`` given to
            :meth:`predict` overrides both (and is not checked).
        level: the dry depth's overall level: ``"network"`` (the depth net's own),
            ``"photometric"`` (each photo's level from a plane sweep of its reflection,
            :mod:`reflectdepth.reflection_level`) or ``"stereo"`` (the median of the
            reflection's stereo depth of the dry pixels, :mod:`reflectdepth.mirror_stereo`,
            where the normal is the reflection's or given and 50 pixels match; the
            photometric level elsewhere).
        shoreline: ``"on"``: the ``"stereo"`` level is the plane's depth at the waterline's
            (:func:`~reflectdepth.shoreline.shoreline_depth`, ``level_source="shoreline"``)
            where it has 50 pixels, whatever the plane's source, else the stereo depth's with
            the waterline's pixels, else the photometric sweep's; the fusion takes the
            stereo depth with the waterline's pixels where it has no match. ``"off"``: the
            stereo depth alone. Bundles default to
            :data:`~reflectdepth.predict_options.DEFAULT_SHORELINE`.
        refine: the objective of test-time refinement: ``"photometric"`` (the paper's loop,
            the training loss of :class:`~reflectdepth.training.depth.DepthSystem`) or
            ``"stereo"`` (:func:`~reflectdepth.training.adapt_objective.refine_depth_net`:
            the photo's reflection stereo depth, the network's own shape kept elsewhere).
        fuse: ``"stereo"`` corrects the dry depth towards the reflection's stereo depth
            where it has matches (:func:`~reflectdepth.mirror_stereo.stereo_correction`, a
            smooth factor; photos whose normal is the pose net's are left alone), after the
            level; ``"none"`` leaves the network's depth as it is.
        depth_slope: the dry depth's range: the network's log depth scaled by this factor
            about its median over the dry pixels, before the level
            (:func:`~reflectdepth.depth_range.with_log_slope`); 1 (the default) leaves it.
            A bundle's ``"predict"`` entry may give one (``adapt`` trains its photos' range
            into the network instead: its bundles keep 1).
        tta: ``"flip"`` averages the depth net's output with its un-flipped output on the
            left-right flipped input (image and mask; one more depth forward); ``"none"`` runs
            it once. Bundles default to :data:`~reflectdepth.predict_options.DEFAULT_TTA`.
        mask_fill: ``"reflection"``: where the plane is the reflection's, land below its
            horizon that the reflection's SIFT matches show to be a reflection becomes water
            (:mod:`reflectdepth.reflection_mask`; :attr:`Prediction.mask_filled` pixels);
            ``"off"``: the segmentation's mask. A user's mask is never changed.

    The defaults of precision, channels-last and compile are the measured winners of
    ``reflectdepth bench`` on CPU (BENCHMARKS.md, "Performance" sections).
    """

    #: ``refine="stereo"``: the refined prediction's dry depth keeps the unrefined one's
    #: median (:func:`~reflectdepth.predict_steps.keep_level`; findings §29 (c)).
    refine_keeps_level: bool = False

    def __init__(
        self,
        networks: Mapping[str, torch.nn.Module],
        network_size: tuple[int, int] | None = None,
        threshold: float = DEFAULT_THRESHOLD,
        config: Mapping[str, Any] | None = None,
        source: Sequence[str] = (),
        device: str | torch.device = "cpu",
        *,
        runtime: str = "torch",
        precision: str = "fp32",
        channels_last: bool = False,
        compile: bool = False,
        plane: str = "network",
        level: str = "network",
        refine: str = "photometric",
        fuse: str = "none",
        depth_slope: float = 1.0,
        tta: str = "none",
        shoreline: str = "off",
        mask_fill: str = "off",
    ) -> None:
        missing = [name for name in ("depth", "pose") if name not in networks]
        if missing:
            raise UserError(
                f"{', '.join(source) or 'weights'}: no {' or '.join(missing)} network in the "
                "weights (a predictor needs depth + pose, and segmentation unless --mask is given)"
            )
        if network_size is not None:
            network_size = (int(network_size[0]), int(network_size[1]))
            predict_steps.check_size(*network_size, "network size")
        threshold = check_threshold(threshold)
        self.device = resolve_device(device)
        self.depth_net = networks["depth"].to(self.device).eval()
        self.pose_net = networks["pose"].to(self.device).eval()
        seg = networks.get("segmentation")
        self.seg_net = None if seg is None else seg.to(self.device).eval()
        self.network_size = network_size
        self.threshold = threshold
        self.config = dict(config or {})
        self.source = [str(s) for s in source]
        if runtime not in RUNTIMES:
            raise UserError(f"--runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
        precision = resolve_precision(precision, self.device, runtime)
        if precision not in PRECISIONS or (precision == "fp16" and self.device.type != "cuda"):
            raise UserError(
                f"precision must be one of {', '.join(PRECISIONS)} or {AUTO_PRECISION} "
                f"(fp16 on CUDA only), got {precision!r} on {self.device}"
            )
        self.runtime, self.precision = runtime, precision
        self.plane = one_of("plane", plane, PLANE_SOURCES)
        self.level = one_of("level", level, LEVEL_SOURCES)
        self.refine = one_of("refine", refine, REFINE_OBJECTIVES)
        self.fuse = one_of("fuse", fuse, FUSE_SOURCES)
        self.depth_slope = predict_options.check_depth_slope(depth_slope)
        self.tta = one_of("tta", tta, TTA_MODES)
        self.shoreline = one_of("shoreline", shoreline, SHORELINE_MODES)
        self.mask_fill = one_of("mask_fill", mask_fill, MASK_FILLS)
        self.channels_last, self.compile = bool(channels_last), bool(compile)
        self._infer = self._inference_networks()

    @classmethod
    def from_weights(
        cls,
        path: PathLike | Sequence[PathLike] | None = None,
        device: str | torch.device = "cpu",
        network_size: tuple[int, int] | None = None,
        threshold: float | None = None,
        **options: Any,
    ) -> Predictor:
        """Load a predictor from exported weights (``NAME.safetensors`` + ``NAME.json``).

        ``path``: one export holding segmentation + depth + pose, or several exports whose
        networks are merged (e.g. a segmentation run and a depth run; later ones win);
        ``None`` = the shipped default model. Weights load strictly (a mismatch or a corrupt
        file raises :class:`UserError` naming the file). ``network_size`` overrides the size
        the depth network was trained at (the export's ``input_size``). ``options``:
        ``runtime``, ``precision``, ``channels_last``, ``compile`` of :class:`Predictor`.
        """
        from reflectdepth.training.export import load_merged

        if path is None:
            default = default_weights_path()
            if not default.is_file():
                raise UserError(NO_DEFAULT_MODEL)
            paths: list[PathLike] = [default]
        elif isinstance(path, str | os.PathLike):
            paths = [path]
        else:
            paths = list(path)
        networks, config = load_merged(paths)
        return cls.from_bundle(networks, config, paths, device, network_size, threshold, **options)

    @classmethod
    def from_bundle(
        cls,
        networks: Mapping[str, torch.nn.Module],
        config: Mapping[str, Any],
        source: Sequence[PathLike] = (),
        device: str | torch.device = "cpu",
        network_size: tuple[int, int] | None = None,
        threshold: float | None = None,
        **options: Any,
    ) -> Predictor:
        """:meth:`from_weights` for networks already loaded from a bundle with JSON
        ``config`` (its size, threshold and ``"predict"`` defaults apply alike). The networks
        are used, not copied: ``adapt`` prepares with the very networks it trains."""
        size = network_size
        if size is None and config.get("input_size"):
            size = tuple(int(v) for v in config["input_size"])
        options = dict(options)
        trained_threshold = bundle_defaults(config, options)
        if threshold is None:
            threshold = DEFAULT_THRESHOLD if trained_threshold is None else trained_threshold
        return cls(networks, size, threshold, config, [str(p) for p in source], device, **options)

    # ------------------------------------------------------------------ description

    @property
    def max_depth(self) -> float:
        """The depth net's largest depth (model units): the plane completion's clip."""
        return float(getattr(self.depth_net, "max_depth", math.inf))

    @property
    def unit_description(self) -> str:
        """What a relative depth of this model measures."""
        return predict_options.unit_description(getattr(self.pose_net, "config", {}))

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable description of the model (recorded next to outputs)."""
        nets = (("segmentation", self.seg_net), ("depth", self.depth_net), ("pose", self.pose_net))
        configs = {name: getattr(net, "config", {}) for name, net in nets if net is not None}
        return predict_options.model_description(self, configs, str(self.device))

    # ------------------------------------------------------------------ prediction

    def predict(
        self,
        image: np.ndarray | PathLike,
        K: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        camera_height: float | None = None,
        refine_steps: int = 0,
        *,
        plane_normal: Sequence[float] | None = None,
        refine_lr: float | None = None,
        progress: bool = False,
    ) -> Prediction:
        """Depth, mask and plane of one image (module docstring for the steps).

        Args:
            image: ``uint8 (H, W, 3)`` RGB (gray, RGBA, 16-bit accepted) or an image file.
            K: ``(3, 3)`` intrinsics of the image at its own resolution, pixels;
                ``None`` = :func:`~reflectdepth.intrinsics.default_intrinsics`.
            mask: ``bool (H, W)`` water mask overriding the segmentation net.
            camera_height: metres above the water: metric output, ``scale = h / d``.
            refine_steps: test-time refinement steps on this image (0 = none).
            plane_normal: ``(3,)`` a known plane normal (e.g. from an IMU) replacing the
                pose net's; the distance stays the model's.
            refine_lr: Adam learning rate of the refinement (default
                :data:`~reflectdepth.predict_options.REFINE_LR`).
            progress: tqdm bar over the refinement steps.
        """
        if refine_steps < 0:
            raise UserError(f"refine steps must be >= 0, got {refine_steps}")
        predict_steps.check_heights([camera_height])
        if refine_steps == 0:
            return self.predict_batch(
                [image],
                None if K is None else [K],
                None if mask is None else [mask],
                [camera_height],
                None if plane_normal is None else [plane_normal],
            )[0]
        rgb, where = predict_steps.load_image(image)
        x, K_in, user_mask = predict_steps.batch_inputs(self, [rgb], [K], [mask], where)
        x_n, K_n, user_mask_n = self._to_network(x, K_in.float(), user_mask)
        with torch.inference_mode():
            prob_n = self._segment(x_n, user_mask_n)
        mask_n = (prob_n >= self.threshold).float().clone()  # a normal (non-inference) tensor
        if self.refine == "stereo":
            first = self._predict_tensors(x, K_in, user_mask, [None], [plane_normal])[0]
            depth_net, info = predict_steps.refine_stereo(
                self, rgb, first, x_n, mask_n, refine_steps, refine_lr, progress
            )
            pose_net = self._infer["pose"]
        else:
            depth_net, pose_net, info = predict_steps.refine_photometric(
                self, x_n, K_n, mask_n, refine_steps, refine_lr, progress
            )
        pred = self._predict_tensors(
            x, K_in, user_mask, [camera_height], [plane_normal], depth_net, pose_net
        )[0]
        if self.refine == "stereo" and self.refine_keeps_level:
            info["level_kept"] = predict_steps.keep_level(first, pred)
        pred.refine_steps, pred.info = refine_steps, info
        return pred

    def predict_batch(
        self,
        images: Sequence[np.ndarray | PathLike],
        Ks: Sequence[np.ndarray | None] | None = None,
        masks: Sequence[np.ndarray | None] | None = None,
        camera_heights: Sequence[float | None] | None = None,
        plane_normals: Sequence[Sequence[float] | None] | None = None,
    ) -> list[Prediction]:
        """:meth:`predict` (without refinement) for several images of ONE size, batched.

        Each list has one entry per image (``None`` entries: the defaults of :meth:`predict`).
        """
        if len(images) == 0:
            raise UserError("no images to predict")
        if camera_heights is not None:
            predict_steps.check_heights(camera_heights)
        loaded = [predict_steps.load_image(im) for im in images]
        rgbs = [rgb for rgb, _ in loaded]
        where = loaded[0][1] if len(loaded) == 1 else "images"
        if len({r.shape for r in rgbs}) > 1:
            raise UserError("predict_batch: all images must have the same size")
        x, K_in, user_mask = predict_steps.batch_inputs(self, rgbs, Ks, masks, where)
        n = len(rgbs)
        heights = list(camera_heights) if camera_heights is not None else [None] * n
        normals = list(plane_normals) if plane_normals is not None else [None] * n
        return self._predict_tensors(x, K_in, user_mask, heights, normals)

    # ------------------------------------------------------------------ internals

    def _to_network(
        self, x: torch.Tensor, K: torch.Tensor, user_mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        h, w = x.shape[-2:]
        size = self.network_size if self.network_size is not None else (w, h)
        return predict_steps.to_network_size(x, K, user_mask, size)

    def _inference_networks(self) -> dict[str, Any]:
        """The callables that run the networks for :meth:`predict` (runtime, format, compile)."""
        nets = {"segmentation": self.seg_net, "depth": self.depth_net, "pose": self.pose_net}
        nets = {k: v for k, v in nets.items() if v is not None}
        if self.runtime == "onnx":
            from reflectdepth.export import onnx_runtime_networks

            return onnx_runtime_networks(nets, self.device)
        if self.channels_last:
            for net in nets.values():
                net.to(memory_format=torch.channels_last)
        if self.compile:
            return {k: torch.compile(v, options={"freezing": True}) for k, v in nets.items()}
        return nets

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "fp32" or self.runtime == "onnx":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if self.precision == "bf16" else torch.float16
        return torch.autocast(self.device.type, dtype=dtype)

    def _format(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def _segment(self, x_n: torch.Tensor, user_mask_n: torch.Tensor | None) -> torch.Tensor:
        if user_mask_n is not None:
            return user_mask_n
        with self._autocast():
            return self._infer["segmentation"](self._format(x_n)).prob.float()

    def _networks_forward(
        self,
        depth_net: torch.nn.Module,
        pose_net: torch.nn.Module,
        x_n: torch.Tensor,
        K_n: torch.Tensor,
        mask_n: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Network depth ``(B, 1, h, w)`` (flip-averaged with ``tta="flip"``) and the pose
        dict, as in training."""
        x_n, mask_n = self._format(x_n), self._format(mask_n)
        with self._autocast():
            depth = depth_net(x_n, mask_n).depth.float()
            if self.tta == "flip":
                flipped = depth_net(x_n.flip(-1), mask_n.flip(-1)).depth.float()
                depth = 0.5 * (depth + flipped.flip(-1))
            real = x_n * (1.0 - mask_n)
            virtual = geometry.flip_vertical(x_n, K_n)
            return depth, pose_net(real, virtual)

    def _predict_tensors(
        self,
        x: torch.Tensor,
        K: torch.Tensor,
        user_mask: torch.Tensor | None,
        camera_heights: Sequence[float | None],
        plane_normals: Sequence[Sequence[float] | None],
        depth_net: torch.nn.Module | None = None,
        pose_net: torch.nn.Module | None = None,
    ) -> list[Prediction]:
        depth_net = self._infer["depth"] if depth_net is None else depth_net
        pose_net = self._infer["pose"] if pose_net is None else pose_net
        b, _, h, w = x.shape
        with torch.inference_mode():
            x_n, K_n, user_mask_n = self._to_network(x, K.float(), user_mask)
            prob_n = self._segment(x_n, user_mask_n)
            mask_n = (prob_n >= self.threshold).float()
            depth_n, pose = self._networks_forward(depth_net, pose_net, x_n, K_n, mask_n)
            if self.depth_slope != 1.0:
                depth_n = predict_steps.apply_depth_slope(depth_n, mask_n, self.depth_slope)
            normal, distance = pose["normal"].float(), pose["distance"].float()
            if any(n is not None for n in plane_normals):
                normal = normal.clone()
                for i, n in enumerate(plane_normals):
                    if n is not None:
                        normal[i] = predict_steps.unit_normal(n).to(normal)
            if user_mask is not None:
                prob, mask = user_mask, user_mask > 0.5
            else:
                prob = F.interpolate(prob_n, size=(h, w), mode="bilinear", align_corners=False)
                mask = prob >= self.threshold
            sources = ["given" if n is not None else "network" for n in plane_normals]
            checks: list[list[str]] = [[] for _ in range(b)]
            rejected: list[dict[str, Any] | None] = [None] * b
            filled = [0] * b
            if self.plane == "reflection":
                normal = normal.clone()
                fill = self.mask_fill == "reflection" and user_mask is None
                for i, given in enumerate(plane_normals):
                    if given is None:
                        sources[i], checks[i], rejected[i], filled[i] = (
                            predict_steps.reflection_normal(
                                x[i], mask[i, 0], K[i], normal, i, prob[i, 0] if fill else None
                            )
                        )
            for i, source in enumerate(sources):
                if source == "network":
                    checks[i] += predict_steps.network_checks(normal[i], mask[i, 0], K[i])
            levels, level_factors = [self.level] * b, [1.0] * b
            stereo: list[np.ndarray | None] = [None] * b
            if self.level == "stereo" or self.fuse == "stereo":
                stereo = predict_steps.stereo_maps(x, mask, K, normal, distance, sources)
            shore = [None] * b
            if self.shoreline == "on" and (self.level == "stereo" or self.fuse == "stereo"):
                shore = predict_steps.shoreline_maps(mask, K, normal, distance)
                stereo = predict_steps.with_shoreline(stereo, shore)
            if self.level in ("photometric", "stereo"):
                factors, levels = predict_steps.level_factors(
                    self.level, depth_n, x_n, K_n, mask, normal, distance, stereo, self.config,
                    shore,
                )  # fmt: skip
                depth_n = depth_n * factors
                level_factors = [float(f) for f in factors.flatten()]
            depth = F.interpolate(depth_n, size=(h, w), mode="bilinear", align_corners=False)
            fused = [0] * b
            if self.fuse == "stereo":
                fused = predict_steps.fuse_stereo(depth, stereo)
            completed = geometry.complete_with_plane(
                depth, mask, normal, distance, K.float(),
                float(getattr(depth_net, "max_depth", math.inf)),
            )  # fmt: skip

        out = []
        for i in range(b):
            d = float(distance[i])
            unit = predict_options.output_unit(camera_heights[i], d, self.unit_description)
            scale = unit["scale"]
            out.append(
                Prediction(
                    depth=(completed[i, 0].cpu().numpy() * scale).astype(np.float32),
                    mask=mask[i, 0].cpu().numpy().astype(bool),
                    water_prob=prob[i, 0].float().cpu().numpy().astype(np.float32),
                    network_depth=(depth[i, 0].cpu().numpy() * scale).astype(np.float32),
                    normal=normal[i].double().cpu().numpy(),
                    distance=d * scale,
                    K=K[i].double().cpu().numpy(),
                    **unit,
                    mask_source="predicted" if user_mask is None else "user",
                    network_size=(int(x_n.shape[-1]), int(x_n.shape[-2])),
                    plane_source=sources[i],
                    level_source=levels[i],
                    level_factor=level_factors[i],
                    plane_checks=checks[i],
                    rejected_normal=rejected[i],
                    fused_pixels=fused[i],
                    mask_filled=filled[i],
                )
            )
        return out
